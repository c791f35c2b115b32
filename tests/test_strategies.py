"""The update strategies and their configuration groups (codgs_warp/update_strategies.py, codgs_warp/config.py):
which fields each reads, how the presets are composed, which strategy the front picks."""

from __future__ import annotations

import pickle
from dataclasses import fields, replace

import numpy as np
import pytest

from codgs_warp.cameras import CameraRig
from codgs_warp.config import (
    FLAT,
    GROUPS,
    PRESETS,
    AnchoredConfig,
    LiftConfig,
    PhotoConfig,
    RigidConfig,
    SelectConfig,
    TrackConfig,
    UpdateConfig,
    VoxelConfig,
)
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
}


def test_every_field_has_exactly_one_reader():
    # every flat knob belongs to one group, and every group to the strategy or stage that reads it (the shared voxel
    # update reads lift, voxels, rigid and select): the groups are what says which knob matters to which algorithm
    claimed = [f for names in OWNERS.values() for f in names]
    dupes = sorted({f for f in claimed if claimed.count(f) > 1})
    every = set(FLAT)
    assert not dupes, f"fields claimed twice: {dupes}"
    assert set(claimed) == every, f"unclaimed: {sorted(every - set(claimed))}; unknown: {sorted(set(claimed) - every)}"
    assert [f.name for f in fields(UpdateConfig)] == list(GROUPS) and len(GROUPS) <= 12


def test_presets_compose_the_anchored_group():
    # the anchored presets are the shared knobs plus one AnchoredConfig (medium's with the vector re-choice); the
    # paper's carry the group's defaults (off)
    group = AnchoredConfig(static_vote_by="gaussian", gaussian_prior=4.0)
    for name in ("light", "medium-photo"):
        assert AnchoredConfig.of(PRESETS[name]) == group == PRESETS[name].anchored
    for name in ("medium", "medium-guard", "heavy"):
        assert AnchoredConfig.of(PRESETS[name]) == AnchoredConfig(
            static_vote_by="gaussian", gaussian_prior=4.0, mv_refine=-1
        )
    for name in ("paper-light", "paper-medium", "paper-heavy"):
        assert AnchoredConfig.of(PRESETS[name]) == AnchoredConfig()
    cfg = UpdateConfig(
        lift=LiftConfig(anchor="keyframe", samples_per_block=16), anchored=AnchoredConfig(mv_smoothing=3)
    )
    assert cfg == UpdateConfig(anchor="keyframe", samples_per_block=16, mv_smoothing=3)
    # flat knobs apply on top of the groups given
    assert UpdateConfig(anchored=AnchoredConfig(mv_smoothing=1), mv_smoothing=3, anchor="keyframe") == cfg.with_(
        samples_per_block=4
    )


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_flat_round_trip_on_every_preset(name):
    # flat() and from_flat() are inverse: the flat names (metrics.json, bench --presets NAME:knob=value, --sweep)
    # carry every knob of every group
    cfg = PRESETS[name]
    flat = cfg.flat()
    assert list(flat) == list(FLAT)
    assert UpdateConfig.from_flat(flat) == cfg
    assert UpdateConfig.from_flat(flat).flat() == flat
    assert UpdateConfig.from_spec(name) == cfg
    for knob, (group, field) in FLAT.items():
        assert getattr(getattr(cfg, group), field) == flat[knob]
    # the copies the code makes keep the groups: with_, dataclasses.replace (flat knobs too), pickle (worker processes)
    assert cfg.with_(photo_huber=1.0).photo.huber == 1.0 == replace(cfg, photo_huber=1.0).photo.huber
    assert pickle.loads(pickle.dumps(cfg)) == cfg and hash(pickle.loads(pickle.dumps(cfg))) == hash(cfg)


def test_unknown_flat_name_is_named_with_a_hint():
    with pytest.raises(ValueError, match=r"unknown knob 'photo_hubr'; did you mean photo_huber"):
        UpdateConfig.from_flat({"photo_hubr": 3.0})
    with pytest.raises(ValueError, match=r"unknown knob 'consensu'.*consensus"):
        UpdateConfig.preset("medium").with_(consensu=1)
    with pytest.raises(ValueError, match=r"unknown knob 'mv_refin'.*mv_refine"):
        UpdateConfig.from_spec("medium:mv_refin=4")
    with pytest.raises(ValueError, match=r"unknown knob 'zzz'"):
        UpdateConfig(zzz=1)
    with pytest.raises(TypeError, match="photo must be a PhotoConfig"):
        UpdateConfig(photo=TrackConfig())


def test_a_group_set_to_none_is_the_stage_off():
    # None (or a group left out) is the group's defaults, the stage off: stored as the group, never as None
    cfg = UpdateConfig.preset("medium-guard").with_(photo=None, track=None)
    assert cfg.photo == PhotoConfig() and not cfg.photo.enabled and not cfg.track.enabled
    assert cfg == UpdateConfig.preset("medium-guard", photo_iterations=0)
    assert cfg.flat()["photo_iterations"] == 0 and cfg.flat()["track_iterations"] == 0
    # a stage off keeps the knobs it was given (they are recorded, and read back)
    off = UpdateConfig(photo_huber=7.0)
    assert not off.photo.enabled and UpdateConfig.from_flat(off.flat()) == off


def test_each_group_validates_its_own_knobs():
    with pytest.raises(ValueError, match="photo_levels"):
        PhotoConfig(levels=9)
    with pytest.raises(ValueError, match="track_stride"):
        TrackConfig(stride=0)
    with pytest.raises(ValueError, match="consensus"):
        VoxelConfig(consensus=0)
    with pytest.raises(ValueError, match="refine_passes"):
        RigidConfig(fit="kabsch", refine_passes=1)
    with pytest.raises(ValueError, match="rule"):
        SelectConfig(rule="xx")
    with pytest.raises(ValueError, match="samples_per_block"):
        LiftConfig(samples_per_block=3)
    with pytest.raises(ValueError, match="mv_refine"):
        AnchoredConfig(mv_refine=99)
    # what one group asks of another is checked where both are known
    with pytest.raises(ValueError, match="gaussian_prior"):
        UpdateConfig(anchored=AnchoredConfig(gaussian_prior=4.0))


def _rig():
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    return CameraRig.from_arrays(Ks=K[None], viewmats=np.eye(4)[None], width=64, height=48)


@pytest.mark.parametrize(
    "preset, strategy",
    [("medium-guard", AnchoredUpdate), ("paper-medium", PaperUpdate), ("medium-photo", AnchoredUpdate)],
)
def test_the_front_picks_the_strategy_of_the_anchor(preset, strategy):
    cfg = UpdateConfig.preset(preset)
    assert strategy_for(cfg) is strategy
    up = MotionUpdater(cfg, _rig(), device="cpu")
    assert type(up.strategy) is strategy and up.strategy.config is cfg
    assert (up.photo_stage is not None) == (cfg.photo.iterations != 0)
    assert [type(s) for s in up.stages] == ([PhotometricRefiner] if cfg.photo.iterations != 0 else [])
    # the keyframe maps exist where the anchored lift or the photometric stage reads them, not otherwise
    assert (up.strategy.key is not None) == (strategy is AnchoredUpdate or cfg.photo.iterations != 0)
    if strategy is AnchoredUpdate:
        assert up.strategy.own == AnchoredConfig.of(cfg)
