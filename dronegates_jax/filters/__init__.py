"""Gate-motion filters: per-axis motion models, Kalman kernels, the IMM (``imm.step``, ``imm.predict``)."""
