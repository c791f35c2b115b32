"""The update strategies and their configuration groups (codgs_warp/update_strategies.py, codgs_warp/config.py):
which fields each reads, how the presets are composed, which strategy the front picks."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from codgs_warp.cameras import CameraRig
from codgs_warp.config import PRESETS, AnchoredConfig, UpdateConfig
from codgs_warp.motion import MotionUpdater
from codgs_warp.photo import PhotometricRefiner
from codgs_warp.track import PhotoTracker
from codgs_warp.update_strategies import AnchoredUpdate, PaperUpdate, VoxelUpdate, strategy_for

OWNERS = {
    "shared (VoxelUpdate)": VoxelUpdate.FIELDS,
    "PaperUpdate": PaperUpdate.FIELDS,
    "AnchoredUpdate": AnchoredUpdate.FIELDS,
    "PhotometricRefiner": PhotometricRefiner.FIELDS,
    "PhotoTracker": PhotoTracker.FIELDS,
    "the front (MotionUpdater picks the strategy)": ("anchor",),
}


def test_every_field_has_exactly_one_reader():
    # a new UpdateConfig field must be claimed by the strategy or stage that reads it (or by the shared table): the
    # tables are what says which knob matters to which algorithm
    claimed = [f for names in OWNERS.values() for f in names]
    dupes = sorted({f for f in claimed if claimed.count(f) > 1})
    every = {f.name for f in fields(UpdateConfig)}
    assert not dupes, f"fields claimed twice: {dupes}"
    assert set(claimed) == every, f"unclaimed: {sorted(every - set(claimed))}; unknown: {sorted(set(claimed) - every)}"


def test_presets_compose_the_anchored_group():
    # the anchored presets are the shared knobs plus one AnchoredConfig (medium's with the vector re-choice); the
    # paper's carry the group's defaults (off)
    group = AnchoredConfig(static_vote_by="gaussian", gaussian_prior=4.0)
    for name in ("light", "medium-photo"):
        assert AnchoredConfig.of(PRESETS[name]) == group
    for name in ("medium", "heavy"):
        assert AnchoredConfig.of(PRESETS[name]) == AnchoredConfig(
            static_vote_by="gaussian", gaussian_prior=4.0, mv_refine=-1
        )
    for name in ("paper-light", "paper-medium", "paper-heavy"):
        assert AnchoredConfig.of(PRESETS[name]) == AnchoredConfig()
    cfg = UpdateConfig.compose(AnchoredConfig(mv_smoothing=3), anchor="keyframe", samples_per_block=16)
    assert cfg == UpdateConfig(anchor="keyframe", samples_per_block=16, mv_smoothing=3)
    with pytest.raises(TypeError):  # a value given twice, in a group and by name
        UpdateConfig.compose(AnchoredConfig(), mv_smoothing=1)


def _rig():
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    return CameraRig.from_arrays(Ks=K[None], viewmats=np.eye(4)[None], width=64, height=48)


@pytest.mark.parametrize(
    "preset, strategy", [("medium", AnchoredUpdate), ("paper-medium", PaperUpdate), ("medium-photo", AnchoredUpdate)]
)
def test_the_front_picks_the_strategy_of_the_anchor(preset, strategy):
    cfg = UpdateConfig.preset(preset)
    assert strategy_for(cfg) is strategy
    up = MotionUpdater(cfg, _rig(), device="cpu")
    assert type(up.strategy) is strategy and up.strategy.config is cfg
    assert (up.photo_stage is not None) == (cfg.photo_iterations != 0)
    assert [type(s) for s in up.stages] == ([PhotometricRefiner] if cfg.photo_iterations != 0 else [])
    # the keyframe maps exist where the anchored lift or the photometric stage reads them, not otherwise
    assert (up.strategy.key is not None) == (strategy is AnchoredUpdate or cfg.photo_iterations != 0)
    if strategy is AnchoredUpdate:
        assert up.strategy.own == AnchoredConfig.of(cfg)
