"""SAC (online, SB3's) with a fused update, for collecting replay-buffer datasets (sb3_pref.data.collect)."""

from sb3_pref.algos.sac.sac import SAC, MlpPolicy, fused_unsupported_reason

__all__ = ["SAC", "MlpPolicy", "fused_unsupported_reason"]
