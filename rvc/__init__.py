"""Autonomous retinal vein cannulation: perception, servoing, control and the simulated bench."""
