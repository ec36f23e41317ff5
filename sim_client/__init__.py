"""sim_client package."""
