"""Visuomotor policies conditioned on FOM-SAM3 (paper III-C, III-D, IV-B): FSAE, Diffusion
Policy and ACT, the scene-level and S2-style baselines, their dataset cache and training."""
