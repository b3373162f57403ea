"""sim_backends/opencr."""
