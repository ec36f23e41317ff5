"""The simulated world: scenarios, vehicles and their drivers, the closed loop in one
process, and the one results type of in-process and through-the-service runs."""
