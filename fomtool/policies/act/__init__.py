"""ACT (Zhao et al.) conditioned on FSAE tokens, as LeRobot lays it out."""

from fomtool.policies.act.configuration_act import ACTConfig
from fomtool.policies.act.modeling_act import ACTPolicy, ACTTemporalEnsembler

__all__ = ["ACTConfig", "ACTPolicy", "ACTTemporalEnsembler"]
