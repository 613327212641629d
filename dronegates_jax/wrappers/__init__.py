"""The env behind other interfaces: Brax (with the re-randomising auto-reset), Gymnasium, gymnax."""
