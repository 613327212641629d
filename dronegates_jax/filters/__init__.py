"""Gate-motion filters: ``models`` (per-axis motion models), ``kalman`` (one-model kernels), ``imm`` (``imm.step``, ``imm.predict``)."""
