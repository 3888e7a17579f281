"""The published boards by name: :mod:`kcpo_gym.core.published`, re-exported here (its home
is ``core`` so that layers below ``leaderboard`` may look a board up)."""

from kcpo_gym.core.published import PUBLISHED_BOARDS, board_dir, boards_dir, resolve_board

__all__ = ["PUBLISHED_BOARDS", "boards_dir", "board_dir", "resolve_board"]
