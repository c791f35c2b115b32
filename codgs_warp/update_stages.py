"""One launcher per stage of the motion update: the host side of kernels/ (which holds kernels, funcs and structs
and launches nothing), called in sequence by the update strategies (:mod:`codgs_warp.update_strategies`).

Every launcher enqueues the kernels of one stage on device buffers that the strategy owns and allocates (the
declared state of :mod:`codgs_warp.update_state`); none allocates, reads back or synchronises, so a step stays
capturable (see the :mod:`codgs_warp.motion` docstring). The stages and their kernels::

    lift               kernels/lift.py        MV samples -> correspondences (p_s, p_d, camera), Eq. 2-4
    chain_origins      kernels/anchor.py      anchored: the blocks' vectors painted, the origin maps chained
    lift_anchored      kernels/anchor.py      anchored: MV samples lifted at the keyframe
    build_voxels       kernels/voxel_hash.py  per scale: hash insert + float64 moments (Eq. 6 inputs)
    fit_voxels         kernels/kabsch.py      per voxel: the fit (:func:`solve_voxels`), validity, refinement, eta
    select_and_apply   kernels/update.py      per Gaussian: scale rule (Eq. 11) and the rigid update (Eq. 12)
    vote_gaussians     kernels/attribution.py anchored: per-Gaussian static votes and states
    score_gaussians    kernels/attribution.py anchored, rule "own": each scale scored by the Gaussian's own samples
    correct_gaussians  kernels/attribution.py anchored: per-Gaussian corrections towards their own observations
    prepare_photometric  kernels/photo.py     beyond the paper: frame t's luminance, gradient, exposure and noise
    enter_photometric    kernels/photo.py     ``photo_enter="moved"``: the voxels moved, or not quiet at the start
    gather_photometric   kernels/photo.py     ``photo_enter="moved"``: the entered voxels' samples, gathered
    level_pictures       kernels/photo.py     a coarser level's blurred pictures (``blur_tent``: the tent blur)
    refine_photometric   kernels/photo.py     per voxel, Gauss-Newton on the decoded train pictures
    tentative_photometric kernels/photo.py    the refined model, for the guard's occlusion render
    guard_photometric    kernels/photo.py     the refined, codec and keyframe poses compared; the choice applied

The photometric launchers take the refinement's groups (``PhotoBuffers``, ``PhotoKeyframe``, ``PhotoLevel`` of
:mod:`codgs_warp.update_state`), the ``PhotoRig`` and scalars; the tracker's (``track_*``) sit beside their solver in
:mod:`codgs_warp.track`.

The arrays that always travel together are bundled. Host-side named tuples: :class:`MotionVectors`,
:class:`RigArrays`, :class:`Correspondences`, :class:`VoxelGrid` (declared in :mod:`codgs_warp.update_state`).
Device structs (``@wp.struct``, built once per allocation by the group that owns the arrays): ``VoxelHash``
(``SampleBuffers.table_value``) and ``VoxelMoments`` (``VoxelBuffers.moments_value``). ``voxels`` is a
:class:`~codgs_warp.update_state.VoxelBuffers` (its fields [S, V] each, ``ray`` [S, V, 43], and ``moments``, the
``VoxelMoments`` over the same arrays); ``key`` a :class:`~codgs_warp.update_state.KeyframeMaps`; ``gauss`` a
:class:`~codgs_warp.update_state.GaussianBuffers`. Counters are the int32 array read at ``counters[base + 5 s + k]``
(kernels/voxel_hash.py); every launcher here takes ``base`` explicitly.
"""

from __future__ import annotations

import warp as wp

from .config import chi2_quantile
from .kernels import anchor as k_anchor
from .kernels import attribution as k_attr
from .kernels import kabsch as k_kabsch
from .kernels import lift as k_lift
from .kernels import mv_refine as k_mv
from .kernels import photo as k_photo
from .kernels import update as k_update
from .kernels import voxel_hash as k_hash
from .update_state import Correspondences, MotionVectors, VoxelGrid

__all__ = [
    "lift",
    "chain_origins",
    "lift_anchored",
    "build_voxels",
    "accumulate_moments",
    "solve_voxels",
    "fit_voxels",
    "refine_voxels",
    "count_inliers",
    "select_and_apply",
    "vote_gaussians",
    "score_gaussians",
    "correct_gaussians",
    "blur_tent",
    "level_pictures",
    "prepare_photometric",
    "screen_photometric",
    "enter_photometric",
    "gather_photometric",
    "refine_photometric",
    "tentative_photometric",
    "guard_photometric",
    "RULES",
    "ON",
    "OFF",
    "AXIS_X",
    "AXIS_Y",
    "SMOOTH_AGREE_PX",
    "NOISE_MIN_SAMPLES",
]

RULES = {"ff": 0, "fr": 1, "ir": 2, "own": 3}
"""``UpdateConfig.rule`` -> the rule code of kernels/update.py."""

ON, OFF = 1, 0
"""The int flags of a kernel's on / off inputs (``use_*``, the per-Gaussian vetoes), named at the launch."""

AXIS_X, AXIS_Y = 0, 1
"""The axis of one pass of the separable tent blur (kernels/photo.py ``blur_tent``)."""

SMOOTH_AGREE_PX = 1.0
"""The smoothing of the painted vectors uses a tap whose vector is within this of the pixel's own, pixels."""

NOISE_MIN_SAMPLES = 256
"""Fewer still samples than this and the pictures' noise is read from every usable sample's residual."""


def lift(
    mv,
    samples_per_axis: int,
    rig,
    depth,
    alpha,
    *,
    image_size: tuple[int, int],
    alpha_threshold: float,
    tau_mot: float,
    corr,
    counters,
    device,
) -> None:
    """Stage ``lift`` (the paper's): each block's MV samples back-projected at the depth of G(t-1) (kernels/lift.py).

    ``mv``: the ``MotionVectorsArg`` of this frame's blocks (``MotionVectors.arg_value``); ``rig``: the ``RigArg``
    (``RigArrays.arg_value``). ``depth``, ``alpha``: float32 [C, Hd, Wd] z-depth (metres) and opacity of G(t-1), any
    resolution: full-resolution pixel u is read at floor(u * (Wd / W, Hd / H)), (W, H) = ``image_size``. ``tau_mot``:
    the largest accepted |p_d - p_s|, metres. Writes ``corr`` (a ``CorrespondencesArg``: p_s, p_d, camera, kept,
    static) and adds the kept correspondences to ``counters[0]``.
    """

    W, H = image_size
    wp.launch(
        k_lift.lift_motion_vectors,
        dim=mv.dst.shape[0],
        inputs=[
            mv,
            samples_per_axis,
            rig,
            depth,
            alpha,
            wp.vec2d(depth.shape[2] / W, depth.shape[1] / H),
            float(alpha_threshold),
            float(tau_mot),
        ],
        outputs=[corr, counters],
        device=device,
    )


def chain_origins(
    mv: MotionVectors, num_blocks, key, *, mv_smoothing: int, device, pictures=None, refine: tuple[int, int] = (0, 12)
) -> None:
    """Stage ``lift``, anchored update, first half: paint each block's vector onto its pixels, optionally refine the
    painted field on the decoded pictures (``pictures``, a ``DecodedLuminance`` of frames t and t-1, with ``refine``
    = (``mv_refine``, ``mv_refine_window``); kernels/mv_refine.py) and smooth it (``mv_smoothing`` pixels, 0 = off),
    and chain the origin maps O_t(u) = O_{t-1}(u + mv(u)) (kernels/anchor.py).

    ``key``: the updater's keyframe maps, [C, H, W] each at full resolution: ``origin`` and ``origin_next`` (vec2
    keyframe pixels; swapped here, so ``key.origin`` is O_t afterwards), ``pixel_mv`` (vec2), ``covered`` (int32,
    zeroed here) and, with smoothing / refinement, ``smooth_mv`` / ``refined_mv`` (vec2, allocated by the caller).
    """

    C, H, W = key.origin.shape
    key.covered.zero_()
    wp.launch(
        k_anchor.fill_block_motion,
        dim=mv.dst.shape[0],
        inputs=[mv.dst, mv.src, mv.size, mv.cam, num_blocks],
        outputs=[key.pixel_mv, key.covered],
        device=device,
    )
    field = key.pixel_mv
    if pictures is not None and refine[0] != 0:
        refine_vectors(key, pictures, iterations=refine[0], window=refine[1], device=device)
        field = key.refined_mv
    if mv_smoothing:
        wp.launch(
            k_anchor.smooth_block_motion,
            dim=(C, H, W),
            inputs=[field, key.covered, int(mv_smoothing), SMOOTH_AGREE_PX],
            outputs=[key.smooth_mv],
            device=device,
        )
        field = key.smooth_mv
    wp.launch(
        k_anchor.chain_origin_map,
        dim=(C, H, W),
        inputs=[key.origin, field, key.covered],
        outputs=[key.origin_next],
        device=device,
    )
    key.swap_origins()


def refine_vectors(key, pictures, *, iterations: int, window: int, device) -> None:
    """The motion-vector refinement (kernels/mv_refine.py): ``key.pixel_mv`` (vec2 [C, H, W], painted block vectors)
    re-estimated per 4x4 tile against ``pictures.cur`` / ``pictures.prev`` (float32 [C, H, W] luminance of frames t
    and t-1) into ``key.refined_mv``: the neighbours' best vector, then ``iterations`` Lucas-Kanade steps over a
    ``window``-pixel square (-1: the selection alone)."""

    C, H, W = key.pixel_mv.shape
    wp.launch(
        k_mv.refine_tile_motion,
        dim=(C, (H + k_mv.TILE - 1) // k_mv.TILE, (W + k_mv.TILE - 1) // k_mv.TILE),
        inputs=[
            key.pixel_mv,
            key.covered,
            pictures.cur,
            pictures.prev,
            pictures.camera_ok,
            max(int(iterations), 0),
            k_mv.SELECT_WINDOW,
            int(window),
        ],
        outputs=[key.refined_mv],
        device=device,
    )


def lift_anchored(
    mv,
    samples_per_axis: int,
    key,
    rig,
    gaussians,
    *,
    alpha_threshold: float,
    tau_mot: float,
    corr,
    links,
    counters,
    device,
) -> None:
    """Stage ``lift``, anchored update, second half: each MV sample lifted at the keyframe through the origin maps
    (kernels/anchor.py), p_s where the model has that keyframe point now (``gaussians``, G(t-1)), p_d on the sample's
    view ray.

    ``mv``, ``rig``: as :func:`lift`. ``key``: the ``KeyframeArg`` of the keyframe maps (``origin`` [C, H, W] O_t;
    ``depth``, ``alpha``, ``gid`` [C, Hd, Wd]; ``means``, ``quats`` [N] the keyframe pose; ``KeyframeMaps.arg_value``).
    Writes ``corr`` and ``links`` (an ``AnchorLinksArg``, [P] each: ``owner`` vec3d current mean of the owning
    Gaussian, metres; ``gid`` int32 owning Gaussian; ``home`` int32 1 = no image motion since the keyframe; ``pk``
    vec3d keyframe surface point, metres); adds the kept correspondences to ``counters[0]``.
    """

    wp.launch(
        k_anchor.lift_anchored_samples,
        dim=mv.dst.shape[0],
        inputs=[
            mv,
            samples_per_axis,
            key,
            float(alpha_threshold),
            rig,
            gaussians.means,
            gaussians.quats,
            float(tau_mot),
        ],
        outputs=[corr, links, counters],
        device=device,
    )


def build_voxels(
    index_points,
    corr: Correspondences,
    grid: VoxelGrid,
    table,
    slot,
    vid,
    voxels,
    *,
    cam_c,
    use_ray: int,
    ray_eps: float,
    counters,
    base: int,
    device,
) -> None:
    """Stage ``voxels``: every kept correspondence hashed into its voxel of every scale by ``index_points`` ([P] vec3d,
    metres: p_d as the paper, p_s or the owner's mean in the anchored update), then the voxels' float64 moments
    accumulated (:func:`accumulate_moments`). ``slot``, ``vid``: int32 [S, P] out, the table slot and the voxel id of
    each correspondence (-1: none). The hash must be empty (keys -1) and the counters zero before the first scale.
    """

    S, P = slot.shape
    v = voxels
    wp.launch(
        k_hash.insert_voxel_keys,
        dim=(S, P),
        inputs=[index_points, corr.valid, corr.num, grid.origin, grid.size, base],
        outputs=[table, slot, v.center, v.moments, use_ray, counters],
        device=device,
    )
    accumulate_moments(
        corr,
        slot,
        table.vid,
        voxels,
        cam_c=cam_c,
        use_ray=use_ray,
        ray_eps=ray_eps,
        vid=vid,
        counters=counters,
        base=base,
        unit=grid.size,
        device=device,
    )


def accumulate_moments(
    corr: Correspondences,
    slot,
    table_vid,
    voxels,
    *,
    cam_c,
    use_ray: int,
    ray_eps: float,
    vid,
    counters,
    base: int,
    unit,
    device,
) -> None:
    """The moments half of :func:`build_voxels` (also the one-voxel fit of :func:`codgs_warp.motion.kabsch`): per
    correspondence with a table slot, its voxel's count, camera mask, sums of a = p_s - centre, b = p_d - centre, a b^T,
    |a|^2, |b|^2 (float64, metres), its ray normal equations (``use_ray``) and static vote; ``vid`` [S, P] out. The
    sums accumulate as fixed point in ``unit`` ([S] float64, metres: the voxel size), so no order of the
    correspondences changes them (kernels/fixed_point.py); the solve (:func:`solve_voxels`) reads them in that unit."""

    S, P = slot.shape
    v = voxels
    wp.launch(
        k_hash.accumulate_voxel_moments,
        dim=(S, P),
        inputs=[
            corr.ps,
            corr.pd,
            corr.cam,
            corr.num,
            slot,
            table_vid,
            v.center,
            base,
            cam_c,
            use_ray,
            float(ray_eps),
            corr.static,
            unit,
        ],
        outputs=[vid, v.moments, counters],
        device=device,
    )


def solve_voxels(
    voxels,
    counters,
    base: int,
    floor,
    frame_params,
    *,
    consensus: int,
    significance: float | None,
    use_f32: bool,
    use_ray: bool,
    static_vote: float,
    unit,
    device,
) -> None:
    """The per-voxel solve of :func:`fit_voxels` (kernels/kabsch.py ``solve_voxel_kabsch``): R, t (Eq. 7, or the
    ray-projected fit), rho, camera count and validity (Eq. 8-9: ``floor`` [S] float64 correspondences, ``consensus``
    cameras), the significance test at false-alarm rate ``significance`` (None: off, the paper) scaled by
    ``frame_params[0]`` (correspondences per independent observation), the static vote (``static_vote``, 0 = off);
    ``unit`` [S] float64 the unit the moments were summed in (:func:`accumulate_moments`).
    Writes ``R``, ``t``, ``rho``, ``valid``, ``ncams`` and zeroes ``inliers`` of ``voxels``."""

    v = voxels
    p = significance if significance is not None else 1e-3  # the thresholds are unread without the test
    wp.launch(
        k_kabsch.solve_voxel_kabsch,
        dim=v.count.shape,
        inputs=[
            counters,
            base,
            v.moments,
            unit,
            floor,
            int(consensus),
            1 if significance is not None else 0,
            float(chi2_quantile(p, 3)),
            float(chi2_quantile(p, 6)),
            frame_params,
            1 if use_f32 else 0,
            1 if use_ray else 0,
            float(static_vote),
        ],
        outputs=[v.R, v.t, v.rho, v.valid, v.ncams, v.inliers],
        device=device,
    )


def fit_voxels(
    corr: Correspondences,
    vid,
    voxels,
    *,
    floor,
    frame_params,
    cam_c,
    tau_in: float,
    consensus: int,
    significance: float | None,
    use_f32: bool,
    use_ray: bool,
    static_vote: float,
    refine_passes: int,
    robust_k: float | None,
    ray_eps: float,
    counters,
    base: int,
    unit,
    device,
) -> None:
    """Stage ``kabsch``: the fit of every occupied voxel (:func:`solve_voxels`, its knobs ``consensus`` to
    ``static_vote`` as there), ``refine_passes`` reweighted ray-fit passes over the correspondences
    (:func:`refine_voxels`, Huber ``robust_k``), then the inlier count of the eta test (:func:`count_inliers`, Eq. 10,
    residual below ``tau_in`` metres; across the view ray with ``use_ray``, ``ray_eps`` its depth floor). ``vid``
    [S, P] the correspondences' voxel ids from :func:`build_voxels`; ``unit`` the [S] voxel sizes, metres (the
    fixed-point unit of the moments and passes)."""
    ray = 1 if use_ray else 0
    solve_voxels(
        voxels,
        counters,
        base,
        floor,
        frame_params,
        consensus=consensus,
        significance=significance,
        use_f32=use_f32,
        use_ray=ray,
        static_vote=static_vote,
        unit=unit,
        device=device,
    )
    for _ in range(refine_passes):
        refine_voxels(
            corr,
            vid,
            voxels,
            cam_c=cam_c,
            ray_eps=ray_eps,
            robust_k=robust_k,
            counters=counters,
            base=base,
            unit=unit,
            device=device,
        )
    count_inliers(corr, vid, voxels, cam_c=cam_c, tau_in=tau_in, use_ray=ray, ray_eps=ray_eps, device=device)


def refine_voxels(
    corr: Correspondences,
    vid,
    voxels,
    *,
    cam_c,
    ray_eps: float,
    robust_k: float | None,
    counters,
    base: int,
    unit,
    device,
) -> None:
    """One reweighted pass of the ray fit (kernels/kabsch.py ``refine_voxel_ray``): the ray normal equations and the
    Huber weights (``robust_k``; None: least squares) of every valid voxel summed again under the current fit, in fixed
    point of ``unit`` ([S] voxel sizes, metres: no order changes the sums), then R, t, rho solved from them."""

    v, SV = voxels, voxels.count.shape
    wp.launch(
        k_hash.zero_voxel_refinement, dim=SV, inputs=[counters, base, SV[1]], outputs=[v.refine_fixed], device=device
    )
    wp.launch(
        k_hash.accumulate_voxel_refinement,
        dim=vid.shape,
        inputs=[
            corr.ps,
            corr.pd,
            corr.cam,
            corr.num,
            vid,
            v.center,
            v.valid,
            v.R,
            v.t,
            v.rho,
            cam_c,
            float(ray_eps),
            float(robust_k or 0.0),
            unit,
        ],
        outputs=[v.refine_fixed],
        device=device,
    )
    wp.launch(
        k_hash.resolve_voxel_refinement,
        dim=SV,
        inputs=[counters, base, unit, v.refine_fixed],
        outputs=[v.ray, v.weight],
        device=device,
    )
    wp.launch(
        k_kabsch.refine_voxel_ray,
        dim=SV,
        inputs=[counters, base, v.count, v.valid, v.ray, v.weight],
        outputs=[v.R, v.t, v.rho],
        device=device,
    )


def count_inliers(
    corr: Correspondences, vid, voxels, *, cam_c, tau_in: float, use_ray: int, ray_eps: float, device
) -> None:
    """The inlier count of the eta test (Eq. 10; kernels/kabsch.py ``count_voxel_inliers``): per voxel, its
    correspondences whose residual under the fit is below ``tau_in`` metres (across the view ray with ``use_ray``)."""

    v = voxels
    wp.launch(
        k_kabsch.count_voxel_inliers,
        dim=vid.shape,
        inputs=[
            corr.ps,
            corr.pd,
            corr.num,
            vid,
            v.center,
            v.R,
            v.t,
            float(tau_in),
            corr.cam,
            cam_c,
            use_ray,
            float(ray_eps),
        ],
        outputs=[v.inliers],
        device=device,
    )


def select_and_apply(
    gaussians,
    grid,
    table,
    fit,
    *,
    rule: str,
    hold,
    scores,
    key_pose,
    selected,
    moved,
    counters,
    base: int,
    device,
) -> None:
    """Stage ``update``: per Gaussian, its voxel at every scale looked up, one valid scale picked by ``rule`` ("ff",
    "fr", "ir" or "own"; Eq. 11) and g' = R g + t, q' = q(R) q applied in place (Eq. 12; kernels/update.py).

    ``grid``: the ``VoxelGridArg`` (``VoxelGrid.arg_value``); ``fit``: the ``VoxelFitArg`` of the voxels
    (``VoxelBuffers.fit_value``). ``hold``: (int32 [N] per-Gaussian vote state, use it 0/1); ``scores``: (float64 [N, S]
    own-observation residual, int32 [N, S] count) of rule "own"; ``key_pose``: (vec3 [N] keyframe means, vec4 [N]
    quats) for the "home" state; each a [1] placeholder where unused (they travel as one ``GaussianVotesArg``, built
    here: ``hold`` changes from frame to frame). ``selected`` int32 [N] out: the scale taken (-1: none); ``moved``
    int32 [N] out: 1 where a moving voxel moved the Gaussian. Adds the moved Gaussians of scale s to
    ``counters[base + 5 s + 2]``.
    """

    votes = k_update.GaussianVotesArg()
    votes.state, votes.use_state = hold[0], int(hold[1])
    votes.score, votes.score_count = scores
    votes.key_means, votes.key_quats = key_pose
    wp.launch(
        k_update.select_and_apply_voxel_motion,
        dim=gaussians.count,
        inputs=[gaussians.means, gaussians.quats, grid, table, fit, RULES[rule], base, counters, votes],
        outputs=[selected, moved],
        device=device,
    )


def vote_gaussians(
    corr: Correspondences, gid, home, gauss, *, static_vote: float, moving_frames: int, count: int, device
) -> None:
    """Stage ``lift``, anchored update, last: per-Gaussian static votes (kernels/attribution.py). Each kept
    correspondence counts for its owning Gaussian (``gid`` [P]), as still when its block showed no motion and as home
    when its origin is its own pixel (``home`` [P]); Gaussians whose observations are mostly still are held this frame,
    those observed moving for ``moving_frames`` frames take no static voxel. Writes ``gauss.obs``, ``still``, ``home``
    (zeroed here), ``moving_run`` and ``hold`` ([N], N = ``count``)."""

    gauss.obs.zero_()
    gauss.still.zero_()
    gauss.home.zero_()
    wp.launch(
        k_attr.count_gaussian_votes,
        dim=corr.ps.shape[0],
        inputs=[gid, corr.valid, corr.static, home, corr.num],
        outputs=[gauss.obs, gauss.still, gauss.home],
        device=device,
    )
    wp.launch(
        k_attr.classify_gaussians,
        dim=count,
        inputs=[gauss.obs, gauss.still, gauss.home, float(static_vote), int(moving_frames)],
        outputs=[gauss.moving_run, gauss.hold],
        device=device,
    )


def score_gaussians(
    corr: Correspondences, gid, vid, voxels, gauss, *, cam_c, ray_eps: float, unit: float, device
) -> tuple:
    """Stage ``update``, first (rule "own"): each scale scored by the residual of the Gaussian's own observations
    under that scale's fit (kernels/attribution.py), summed in fixed point of ``unit`` metres squared (no order changes
    the sums). ``gid`` [P] owning Gaussians, ``vid`` [S, P] voxel ids. Writes and returns (``gauss.score`` float64
    [N, S], ``gauss.score_count`` int32 [N, S]), zeroed here."""

    v = voxels
    gauss.score_fixed.zero_()
    gauss.score_count.zero_()
    u2 = float(unit) ** 2
    wp.launch(
        k_attr.score_gaussian_scales,
        dim=vid.shape,
        inputs=[corr.ps, corr.pd, corr.cam, gid, corr.num, vid, v.center, v.R, v.t, v.valid, cam_c, float(ray_eps), u2],
        outputs=[gauss.score_fixed, gauss.score_count],
        device=device,
    )
    wp.launch(
        k_attr.resolve_gaussian_scores,
        dim=gauss.score.shape,
        inputs=[gauss.score_fixed, u2],
        outputs=[gauss.score],
        device=device,
    )
    return gauss.score, gauss.score_count


def correct_gaussians(
    corr: Correspondences,
    gid,
    pk,
    key,
    gaussians,
    gauss,
    *,
    cam_c,
    ray_eps: float,
    prior: float,
    tau_mot: float,
    device,
) -> None:
    """Stage ``update``, last (anchored, ``gaussian_prior``): each moved Gaussian follows what its own anchored
    observations still show (``pk`` [P] keyframe surface points, ``gid`` [P] owners, ``key`` the keyframe pose), shrunk
    to its voxel's motion by ``prior`` observations' worth and clipped to ``tau_mot`` metres (kernels/attribution.py;
    the sums in fixed point of ``tau_mot``, so no order changes them). Moves ``gaussians.means`` in place;
    ``gauss.corr_fixed``, ``corr_n`` zeroed and written here."""

    gauss.corr_fixed.zero_()
    gauss.corr_n.zero_()
    wp.launch(
        k_attr.accumulate_gaussian_residuals,
        dim=corr.ps.shape[0],
        inputs=[
            pk,
            corr.pd,
            corr.cam,
            gid,
            corr.valid,
            corr.num,
            key.means,
            key.quats,
            gaussians.means,
            gaussians.quats,
            gauss.moved,
            cam_c,
            float(ray_eps),
            float(tau_mot),
        ],
        outputs=[gauss.corr_fixed],
        device=device,
    )
    wp.launch(
        k_attr.apply_gaussian_corrections,
        dim=gaussians.count,
        inputs=[gauss.corr_fixed, float(tau_mot), gauss.moved, float(prior), float(tau_mot)],
        outputs=[gaussians.means, gauss.corr_n],
        device=device,
    )


def blur_tent(src, radius: int, tmp, out, *, device) -> None:
    """``src`` float32 [C, H, W] under a separable tent blur of ``radius`` pixels into ``out`` (same shape), through
    the scratch ``tmp`` (kernels/photo.py ``blur_tent``: x, then y)."""
    wp.launch(k_photo.blur_tent, dim=src.shape, inputs=[src, int(radius), AXIS_X], outputs=[tmp], device=device)
    wp.launch(k_photo.blur_tent, dim=src.shape, inputs=[tmp, int(radius), AXIS_Y], outputs=[out], device=device)


def level_pictures(buffers, level, frame, *, device) -> None:
    """Point ``frame`` (a ``PhotoFrame``) at ``level``'s pictures (a :class:`~codgs_warp.update_state.PhotoLevel`),
    blurring frame t's luminance ``buffers.lum`` for it first where the level blurs (and differentiating it)."""
    if level.blur_px:
        blur_tent(buffers.lum, level.blur_px, buffers.blur_tmp, level.lum, device=device)
        wp.launch(
            k_photo.luminance_gradient, dim=level.lum.shape, inputs=[level.lum], outputs=[level.grad], device=device
        )
    frame.lum, frame.grad = level.lum, level.grad


def prepare_photometric(
    buffers,
    key,
    rig,
    img,
    gaussians,
    frame,
    *,
    exposure: bool,
    min_samples: int,
    gradient: bool = True,
    screen: bool = False,
    device,
) -> None:
    """Stage ``photo``, first: frame t's pictures ``img`` (uint8 [C, H, W, 3], RGB) blurred and differentiated
    (``gradient``: only the Gauss-Newton steps read the gradient, so the guard alone skips it), the cameras' exposure
    (``exposure``) and the pictures' noise level from the residual histogram of the samples whose owner the codec fit
    left at its keyframe pose (kernels/photo.py). ``buffers``: the :class:`~codgs_warp.update_state.PhotoBuffers`;
    ``key``: the GOP's :class:`~codgs_warp.update_state.PhotoKeyframe`; ``rig``: the ``PhotoRig``; ``frame``: the
    ``PhotoFrame``. ``screen`` (``photo_enter="moved"``): the exposure and the noise from the pictures at the slots
    of the voxels the codec left still (:func:`screen_photometric`), no sample read."""
    b, d = buffers, device
    shape = b.lum.shape
    wp.launch(k_photo.blur_luminance, dim=shape, inputs=[img], outputs=[b.lum], device=d)
    if gradient:
        wp.launch(k_photo.luminance_gradient, dim=shape, inputs=[b.lum], outputs=[b.grad], device=d)
    if screen:
        screen_photometric(b, key, gaussians, frame, exposure=exposure, min_samples=min_samples, device=d)
        return
    pose = key.pose_value(gaussians)
    P = key.num_samples
    if exposure:
        b.exposure_sums.zero_()
        wp.launch(k_photo.accumulate_exposure, dim=P, inputs=[key.samples, pose, rig, frame, b.exposure_sums], device=d)
        wp.launch(
            k_photo.solve_exposure,
            dim=b.exposure.shape[0],
            inputs=[b.exposure_sums, max(int(min_samples), 64)],
            outputs=[b.exposure],
            device=d,
        )
    b.hist.zero_()
    b.hist_all.zero_()
    wp.launch(k_photo.histogram_residuals, dim=P, inputs=[key.samples, pose, rig, frame, b.hist, b.hist_all], device=d)
    wp.launch(
        k_photo.noise_from_histogram, dim=1, inputs=[b.hist, b.hist_all, NOISE_MIN_SAMPLES], outputs=[b.sigma], device=d
    )


def slot_grid(buffers, stride: int) -> tuple[int, int, int]:
    """(C, Hs, Ws): the sample slots' grid of ``buffers``' pictures at ``stride`` (kernels/photo.py
    ``build_photo_samples``)."""
    C, H, W = buffers.shape
    s = int(stride)
    return C, (H + s - 1) // s, (W + s - 1) // s


def mark_moved(key, level, gaussians, *, device) -> None:
    """``level.entry.moved``: 1 for each voxel of ``level`` a Gaussian of which the codec fit moved this frame."""
    e = level.entry
    e.moved.zero_()
    if gaussians.count:
        wp.launch(
            k_photo.mark_moved_voxels,
            dim=gaussians.count,
            inputs=[level.gauss_vid, key.means, key.quats, gaussians.means, gaussians.quats],
            outputs=[e.moved],
            device=device,
        )


def screen_photometric(buffers, key, gaussians, frame, *, exposure: bool, min_samples: int, device) -> None:
    """``photo_enter="moved"``, first: the finest level's moved voxels, then the exposure and the noise of
    :func:`prepare_photometric` from frame t's pictures at the slots of the voxels the codec left still (the residual
    of such a sample at its start is its pixel's difference to the keyframe's: kernels/photo.py ``screen_*``)."""
    b, d, level = buffers, device, key.levels[-1]
    mark_moved(key, level, gaussians, device=d)
    grid, stride, vid, moved = key.slot_grid, key.stride, level.samples.vid, level.entry.moved
    if exposure:
        b.exposure_sums.zero_()
        wp.launch(
            k_photo.screen_exposure,
            dim=grid,
            inputs=[vid, moved, b.lum, b.key_lum, frame.camera_ok, stride, b.exposure_sums],
            device=d,
        )
        wp.launch(
            k_photo.solve_exposure,
            dim=b.exposure.shape[0],
            inputs=[b.exposure_sums, max(int(min_samples), 64)],
            outputs=[b.exposure],
            device=d,
        )
    b.hist.zero_()
    b.hist_all.zero_()
    hist_in = [vid, moved, b.lum, b.key_lum, b.exposure, frame.camera_ok, stride, b.hist, b.hist_all]
    wp.launch(k_photo.screen_residuals, dim=grid, inputs=hist_in, device=d)
    wp.launch(
        k_photo.noise_from_histogram, dim=1, inputs=[b.hist, b.hist_all, NOISE_MIN_SAMPLES], outputs=[b.sigma], device=d
    )


def enter_photometric(
    buffers, key, level, gaussians, frame, *, huber_k: float, quiet: float, min_samples: int, mark: bool, device
) -> None:
    """``photo_enter="moved"``, per level: which voxels enter (the codec moved them, ``mark``: marked here, else by
    :func:`screen_photometric`; or, ``quiet`` > 0, their pictures' mean Huber cost at the start exceeds ``quiet
    sigma^2 / 2`` over at least ``min_samples`` samples), their samples per voxel in ``level.entry.counts`` and the
    voxels and samples entered in ``level.entry.totals`` (which the stage reads back to size
    :func:`gather_photometric`)."""
    b, d, e = buffers, device, level.entry
    if mark:
        mark_moved(key, level, gaussians, device=d)
    e.totals.zero_()
    if quiet > 0:
        e.costs.zero_()
        k = wp.float64(float(huber_k))
        wp.launch(
            k_photo.screen_costs,
            dim=key.slot_grid,
            inputs=[level.samples.vid, b.lum, b.key_lum, b.exposure, frame.camera_ok, key.stride, b.sigma, k],
            outputs=[e.costs],
            device=d,
        )
    wp.launch(
        k_photo.enter_photo_voxels,
        dim=e.moved.shape[0],
        inputs=[e.moved, e.costs, e.start, b.sigma, wp.float64(float(quiet)), int(min_samples)],
        outputs=[e.counts, e.totals],
        device=d,
    )


def gather_photometric(level, samples: int, *, device) -> None:
    """``photo_enter="moved"``: the ``samples`` samples of the voxels that entered (:func:`enter_photometric`)
    gathered voxel by voxel into ``level.entry.compact``, which the level's sample passes then read
    (``level.active``)."""
    e = level.entry
    if samples:
        wp.utils.array_scan(e.counts, e.ends, inclusive=True)
        wp.launch(
            k_photo.gather_entered_samples,
            dim=samples,
            inputs=[e.ends, e.counts, e.start, e.order, level.samples],
            outputs=[e.compact],
            device=device,
        )
    level.active, level.active_count = e.compact, int(samples)


def reset_photo_level(key, level, gaussians, *, device) -> None:
    """The voxel centres of ``level`` from the Gaussians' means, and every correction reset to the identity (the pose
    the codec fit, or the level above, left): the start of :func:`refine_photometric`."""
    vox = level.voxels
    level.centre_sum.zero_()
    vox.count.zero_()
    if gaussians.count:
        wp.launch(
            k_photo.accumulate_voxel_centers,
            dim=gaussians.count,
            inputs=[level.gauss_vid, gaussians.means, vox, level.centre_sum, key.anchor],
            device=device,
        )
    wp.launch(
        k_photo.reset_photo_voxels, dim=vox.center.shape[0], inputs=[level.centre_sum, key.anchor, vox], device=device
    )


def refine_photometric(
    buffers,
    key,
    rig,
    level,
    gaussians,
    frame,
    *,
    iterations: int,
    huber_k: float,
    prior: float,
    ray_prior: float,
    min_samples: int,
    device,
) -> None:
    """Stage ``photo``, per level (a :class:`~codgs_warp.update_state.PhotoLevel`, coarse to fine): the voxel centres,
    every correction reset to the identity (the pose the codec fit, or the level above, left), then ``iterations`` x
    (normal equations, damped solve); the rest as in :func:`prepare_photometric`. :func:`guard_photometric` moves."""
    d = device
    vox = level.voxels
    V = vox.center.shape[0]
    pose = key.pose_value(gaussians)
    reset_photo_level(key, level, gaussians, device=d)
    max_shift = 0.5 * float(level.scale_m)  # a step moves a voxel by at most half its size
    for it in range(int(iterations)):
        vox.moments.zero_()
        if level.active_count:
            wp.launch(
                k_photo.accumulate_photo_normals,
                dim=level.active_count,
                inputs=[level.active, pose, rig, frame, vox, buffers.sigma, wp.float64(huber_k)],
                device=d,
            )
        first_step = ON if it == 0 else OFF
        wp.launch(
            k_photo.solve_photo_step,
            dim=V,
            inputs=[
                vox,
                buffers.sigma,
                int(min_samples),
                wp.float64(prior),
                wp.float64(ray_prior),
                wp.float64(k_photo.LM_DAMPING),
                wp.float64(k_photo.QUIET_FACTOR),
                first_step,
                wp.float64(max_shift),
                wp.float64(k_photo.MAX_STEP_ANGLE),
            ],
            device=d,
        )


def codec_depth_points(level, key, rig, gaussians, frame, scratch, out, probe, *, device) -> None:
    """Stage ``photo``, the guard alone, before its costs: the occlusion test's depth of the codec-updated model at
    the pixels that test reads and nowhere else (kernels/photo.py ``codec_depth_points``: per sample of ``level``'s
    active list the depth-map pixel its codec pose reads; ``probe.sample`` composites the model's depth at those
    pixels' centres; ``scatter_depth_points`` writes them into ``out`` [C, Hd, Wd]). ``scratch``: (points wp.vec2,
    cams int32, pixels int32), each [P] for the P = ``level.active_count`` samples."""
    points, cams, pixels = scratch
    P = points.shape[0]
    if P == 0:
        return
    pose = key.pose_value(gaussians)
    Hd, Wd = out.shape[1], out.shape[2]
    wp.launch(
        k_photo.codec_depth_points,
        dim=P,
        inputs=[level.active, pose, rig, frame, int(Wd), int(Hd)],
        outputs=[points, cams, pixels],
        device=device,
    )
    values = probe.sample(gaussians, points, cams)
    wp.launch(k_photo.scatter_depth_points, dim=P, inputs=[cams, pixels, values], outputs=[out], device=device)


def tentative_photometric(buffers, key, level, gaussians, out_means, out_quats, *, device) -> None:
    """The refined model of ``level`` with every voxel's correction applied (into ``out_means`` / ``out_quats`` [N],
    copies of the current pose made here), for the depth render of the guard's occlusion test."""
    wp.copy(out_means, gaussians.means)
    wp.copy(out_quats, gaussians.quats)
    if gaussians.count:
        tentative, vetoes, state = ON, [key.gauss_costs, OFF, OFF], [buffers.no_state, OFF]
        wp.launch(
            k_photo.apply_photo_motion,
            dim=gaussians.count,
            inputs=[level.gauss_vid, level.voxels, key.means, key.quats, tentative, *vetoes, *state],
            outputs=[out_means, out_quats],
            device=device,
        )


def guard_photometric(
    buffers,
    key,
    rig,
    level,
    gaussians,
    frame,
    *,
    huber_k: float,
    margin: float,
    f_ratio: float,
    samples_per_obs: float,
    min_samples: int,
    attribute: bool,
    attribute_keyframe: bool = False,
    gauss_state=None,
    refined: bool = True,
    device,
) -> None:
    """Stage ``photo``, per level, last: the costs of the three candidate poses (keyframe, current, refined; without
    ``refined`` no Gauss-Newton step ran, so the refined candidate is the current pose and is not evaluated again), the
    choice per voxel (kernels/photo.py, select_photo_motion) and the move of ``gaussians`` in place (``attribute``:
    each Gaussian's own samples veto its voxel's refined correction, ``attribute_keyframe``: its voxel's return to the
    keyframe pose; ``gauss_state``: the codec update's per-Gaussian state [N], whose still and home Gaussians keep the
    codec pose; ``samples_per_obs``: samples that count as one independent observation in the F test). Writes
    ``buffers.totals`` and ``buffers.choices`` (zeroed here)."""
    d, b = device, buffers
    vox = level.voxels
    pose = key.pose_value(gaussians)
    b.totals.zero_()
    b.choices.zero_()
    per_gaussian = ON if attribute or attribute_keyframe else OFF
    if per_gaussian:
        key.gauss_costs.zero_()
    costs_in = [level.active, pose, rig, frame, vox, b.sigma, wp.float64(huber_k)]
    if level.active_count:
        wp.launch(
            k_photo.accumulate_photo_costs,
            dim=level.active_count,
            inputs=[*costs_in, b.totals, key.gauss_costs, per_gaussian, ON if refined else OFF],
            device=d,
        )
    tests = [wp.float64(margin), wp.float64(f_ratio), wp.float64(samples_per_obs), int(min_samples)]
    wp.launch(
        k_photo.select_photo_motion,
        dim=vox.center.shape[0],
        inputs=[vox, b.sigma, *tests, b.choices, b.totals],
        device=d,
    )
    if gaussians.count:
        tentative = OFF
        vetoes = [key.gauss_costs, ON if attribute else OFF, ON if attribute_keyframe else OFF]
        state = [b.no_state, OFF] if gauss_state is None else [gauss_state, ON]
        wp.launch(
            k_photo.apply_photo_motion,
            dim=gaussians.count,
            inputs=[level.gauss_vid, vox, key.means, key.quats, tentative, *vetoes, *state],
            outputs=[gaussians.means, gaussians.quats],
            device=d,
        )
