"""Shared plumbing, one home per concept: the control-box validator and finite checks
(:mod:`~kcpo_gym.core.validation`), the atomic file writer, checksums and cross-process locks
(:mod:`~kcpo_gym.core.files`), the command-line error convention (:mod:`~kcpo_gym.core.cli`),
the machine a result was computed on (:mod:`~kcpo_gym.core.platform`) and the published boards by
name (:mod:`~kcpo_gym.core.published`).

Everything above (envs, control, experts, data, policies, leaderboard) uses these; nothing here
imports the rest of kcpo-gym.
"""
