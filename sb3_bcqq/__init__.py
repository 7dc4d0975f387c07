"""sb3-bcqq: offline discrete BCQ with variational quantum circuits for Stable-Baselines3."""
