"""Simulated peers that speak the real protocols, so everything runs without hardware."""
