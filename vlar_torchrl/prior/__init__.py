"""The KDE action prior (eq. 6) and the Top-k expansion of the search (eq. 2).

* :mod:`.config`: :class:`KDEPriorConfig`, how a prior is fitted;
* :mod:`.fit`: action windows of episodes, grouping per task, the bandwidth rules and
  kernels (:func:`fit_kde`), reading a LeRobot dataset's actions;
* :mod:`.kde`: :class:`KDEPrior`, the module: sampling, Top-k expansion, task index;
* :mod:`.density`: its densities, eq. (6) and the expansions' bounded one;
* :mod:`.saving`: its ``save_pretrained`` / ``from_pretrained`` hooks.
"""

from __future__ import annotations

from .config import KDEPriorConfig
from .fit import FittedKDE, action_windows, episode_points, fit_kde
from .kde import CANDIDATES_KEY, LOG_PROB_KEY, KDEPrior

__all__ = [
    "CANDIDATES_KEY",
    "LOG_PROB_KEY",
    "FittedKDE",
    "KDEPrior",
    "KDEPriorConfig",
    "action_windows",
    "episode_points",
    "fit_kde",
]
