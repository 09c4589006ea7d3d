"""The batched sweep: grid, lane Runge-Kutta integrator, per-chunk kernel, devices, store."""
