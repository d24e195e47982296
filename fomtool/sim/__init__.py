"""The simulated lab: a MuJoCo world of fine-grained objects, a PiPER-like arm and two cameras."""
