"""Frozen parameter groups are bitwise unchanged through the real loop; trainable ones change."""

from __future__ import annotations

import re

import numpy as np

import _tiny
from _harness import REFERENCE_STEPS


def test_frozen_groups_bitwise_unchanged_trainable_changed(reference_run):
    initial = reference_run["initial"]
    final = _tiny.checkpoint_state(reference_run["workdir"], REFERENCE_STEPS)["params"]
    final = {k.replace("']['", "/").strip("[]'"): v for k, v in _tiny.flat(final).items()}
    assert set(final) == set(initial)

    # The spatial encoder's blocks and norm (its own rule) and the vision tower (optimizer.frozen) are frozen;
    # the SE's scale token and projections, the language model, adapter and head train.
    se_trainable = re.compile(r"^spatial_encoder/(scale_token|proj_embed|final_projection)")
    frozen = [k for k in final
              if (k.startswith("spatial_encoder/") and not se_trainable.search(k)) or k.startswith("vlm/visual/")]
    trainable = [k for k in final if k not in frozen]
    assert any(k.startswith("spatial_encoder/") for k in frozen) and any(k.startswith("vlm/visual/") for k in frozen)
    assert any(se_trainable.search(k) for k in trainable) and any(k.startswith("head/") for k in trainable)

    changed_frozen = [k for k in frozen if not np.array_equal(final[k], initial[k]["value"])]
    assert not changed_frozen, f"frozen parameters changed: {changed_frozen[:5]}"
    # Every trainable tensor moves (lr 1e-3 Adam steps move any leaf with a nonzero gradient), except the
    # head's zero-initialised learned positions, whose gradient is real but may round away: check groups.
    for group in ("spatial_encoder/", "vlm/language_model/", "adapter/", "head/"):
        keys = [k for k in trainable if k.startswith(group)]
        moved = [k for k in keys if not np.array_equal(final[k], initial[k]["value"])]
        assert len(moved) >= 0.9 * len(keys), f"{group}: only {len(moved)} of {len(keys)} trainable leaves changed"

    # Frozen leaves keep no Adam moments: the optimizer state holds nothing of their shape.
    opt_state = _tiny.flat(_tiny.checkpoint_state(reference_run["workdir"], REFERENCE_STEPS)["opt_state"])
    frozen_scalars = sum(initial[k]["value"].size for k in frozen)
    trainable_scalars = sum(initial[k]["value"].size for k in trainable)
    state_scalars = sum(np.asarray(v).size for v in opt_state.values())
    assert 2 * trainable_scalars <= state_scalars < 2 * trainable_scalars + frozen_scalars
