"""Stability analysis: abscissa maps, Floquet rate, Monte Carlo and the worst-case search."""
