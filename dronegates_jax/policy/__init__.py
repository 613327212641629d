"""The policy and value networks (Brax's PPO networks) and the deterministic policy built from them."""
