"""fomtool: persistent fine-grained-object memory for a frozen SAM3, and FO-focused policies."""

__version__ = "0.1.0"
