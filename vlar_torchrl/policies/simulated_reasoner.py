"""The ``reasoner`` policy factory under its first name.

The factory now lives in :mod:`vlar_torchrl.components.policy_args`
(:func:`~vlar_torchrl.components.policy_args.make_reasoner_policy`): it checks the JSON
options and builds the reasoner through the typed
:class:`~vlar_torchrl.components.ReasonerSpec`. Its default is no longer only the
simulator and the oracle value, hence the new name; these names stay importable.
"""

from __future__ import annotations

from vlar_torchrl.components.policy_args import make_reasoner_policy
from vlar_torchrl.components.prior import load_prior

__all__ = ["load_prior", "make_simulated_reasoner"]

#: the ``reasoner`` policy factory (the same function, with its ``env_requirements``)
make_simulated_reasoner = make_reasoner_policy
