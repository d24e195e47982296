"""Measurements that explain results: where grasps miss, what a segmenter finds on rollout
scenes, how masks agree, what features tell look-alikes apart, and the policy cache's filler.

Each module is a command (`python -m fomtool.diagnostics.<name> --help`; the same through
`bench/diagnostics/<name>.py` or `bench/reproduce/fill_policy_cache.py`) and a library the
tests import. The benchmarks of speed and memory are in bench/benchmarks/.
"""
