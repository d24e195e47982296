"""Robots: the PiPER CAN protocol and driver, and the simulated PiPER on the same bus."""
