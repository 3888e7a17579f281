"""Shared plumbing, one home per concept: the control-box validator and finite checks
(:mod:`~kcpo_gym.core.validation`), the atomic file writer, checksums and cross-process locks
(:mod:`~kcpo_gym.core.files`), and the command-line error convention (:mod:`~kcpo_gym.core.cli`).

Everything above (envs, control, experts, data, policies, leaderboard) uses these; nothing here
imports the rest of kcpo-gym.
"""
