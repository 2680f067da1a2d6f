"""Frame -> poses: networks -> mask -> back-project -> vote -> Horn -> radial fit -> (registration) -> (ICP).

One Estimator holds one or more bundles (one object each) and their
onnxruntime sessions. estimate() never raises for a bad frame or a failed
stage: every object gets a PoseResult with a status

    ok              pose found and confident
    not_found       too few segmented pixels with depth
    low_confidence  a pose, but few scene points agree with it
    error           bad input or a stage failed; ``reason`` says why

and the time each stage took.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numba
import numpy as np

from edge import candidates, cells, colour, geometry, horn, icp, metrics, outline, radial_fit, register, voting, zoom
from edge.bundle import Bundle
from edge.infer import BundleNetworks, output_to_frame_pixels, preprocess, scale_intrinsics, session_key

# "vote" includes masking and back-projection (a few % of it)
STAGES = ("preprocess", "infer", "vote", "horn", "fit", "refine", "register", "icp")
OK, NOT_FOUND, LOW_CONFIDENCE, ERROR = "ok", "not_found", "low_confidence", "error"


@dataclass
class PoseResult:
    """The estimate for one object in one frame.

    R (3,3), t (3,) metres, model-to-camera; None unless status is ok or
    low_confidence. confidence: fraction of the object's segmented scene points
    lying within ``inlier_distance`` of the posed model surface (0..1).
    vote_scores (3,): each keypoint's vote support (fraction of voters whose
    sphere passes the peak). keypoints (3,3): the voted scene keypoints.
    timings: seconds per stage (STAGES).
    n_candidates: blobs of the mask (edge.candidates) found in the pass the pose comes
    from (0: not looked for, config candidates <= 1); candidate: the one posed, largest
    first from 0, or -1 for all segmented pixels together (the only choice with fewer
    than 2 blobs). coverage: fraction of the posed model's expected visible surface the
    posed pixels explain (the parts the scene hides not counted), visible: the fraction of its
    surface facing the camera that the scene does not hide (edge.candidates), both of the
    pose as reported. status ok: confidence, coverage and visible reach the bundle's threshold
    and the config's ok_min_coverage and ok_min_visible (Estimator.distrust).
    instance: which pose of this object in this frame (0 the best supported; more with
    config max_instances > 1, one per blob the scene supports, see Estimator._instances).
    registered: the pose is the global registration of the posed pixels (edge.register),
    which the scene supported more than the voted pose.
    rival: with config ok_unique, the distance (metres, ADD(-S)) of another pose of the same
    pixels that the scene supports within ok_rival_margin as well, which makes the pose not ok
    (0: none found, or not looked for).
    flush: the share of the pose's outline where the scene's surface runs on at the model's depth
    (edge.outline); above config ok_max_flush the pose is not ok (None: not computed).
    colour: the chromaticity distance between the bundle's colour and the pixels the pose shows
    (edge.colour); above config ok_max_colour the pose is not ok (None: not computed, as for a
    bundle without a colour; NaN: too few bright pixels to judge).
    """
    obj_id: int
    name: str
    status: str
    reason: str = ""
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    confidence: float = 0.0
    vote_scores: np.ndarray | None = None
    keypoints: np.ndarray | None = None
    n_points: int = 0
    zoom: float = 1.0  # magnification of the pass the pose comes from (1: the whole-frame pass)
    icp_applied: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    n_candidates: int = 0
    candidate: int = -1
    coverage: float | None = None
    visible: float | None = None
    instance: int = 0
    registered: bool = False
    rival: float = 0.0
    flush: float | None = None
    colour: float | None = None

    @property
    def has_pose(self) -> bool:
        return self.R is not None and self.status in (OK, LOW_CONFIDENCE)

    @property
    def vote_support(self) -> float:
        return float(np.mean(self.vote_scores)) if self.vote_scores is not None else 0.0


# for bundles without a threshold of their own: demo bundle on sim_inputs/duck, right poses
# (ADD < 10% d) scored 0.969-1.0 (1 of 38 below 0.98), wrong ones 0.67-0.999 (8 of 10 below)
DEFAULT_MIN_CONFIDENCE = 0.98


@dataclass
class EstimatorConfig:
    threads: int = 2  # onnxruntime intra-op threads per session
    # onnxruntime threads spin between runs unless told not to; a spinning pool loses badly
    # to any other busy thread (reader, DepthAI, streamer): 21 vs 35 fps replaying here
    spinning: bool = False  # only ever honoured with a single session in the process
    vote_threads: int = 1  # numba threads for voting; 2 OpenMP threads next to onnxruntime's
    # on 2 cores measured 3-17x slower under load than 1 (4 ms vs 12-69 ms per frame)
    # objects of a frame posed at once, one thread each (finish): the numba kernels release the GIL, so
    # the second core, idle while one thread poses, takes the next object (docs/training.md). Only with
    # vote_threads 1 (one kind of parallelism at a time); a one-object bundle is posed on the caller's thread
    object_threads: int = 2
    icp: bool = False
    # the model registered on the posed pixels' depth from rotations all over SO(3) (edge.register),
    # kept when the scene supports it more than the voted pose: "auto" for poses that are not ok
    # (Estimator.distrust), "always", or "off". A briefly trained network segments well long before its radii
    # vote right (30-minute duck bundle: 0/24 voted, 24/24 registered on its unoccluded test scene)
    register: str = "auto"
    register_starts: int = 64
    # below this voted support (agreement x coverage) on every pose of an object's blobs, the votes cannot
    # tell the blobs apart: each is registered, and the rank of the registered poses decides
    # (Estimator._registered_rank), when the pose kept is not ok
    min_voted_support: float = 0.5
    # each pose refined on its own segmented points (edge.register.refine) before the ok rule: a
    # voted pose a few mm off sits on either side of the 10% line, so ok would be a coin toss there
    refine: bool = True
    # the rigid model fitted to every vote sphere after Horn (edge.radial_fit): measured on the
    # demo scenes it doubled ADD accuracy over Horn on the voted keypoints alone
    radial_fit: bool = True
    fit_iterations: int = 15
    # the bundle's magnified second pass for small objects (edge.zoom), when it has one: "always",
    # "auto" (only when the first pass's pose, refined, is not ok: an ok pose needs no closer look), "off"
    zoom: str = "auto"
    # with a zoom pass, also pose the first pass and keep the pose the scene agrees with more
    # (demo bundle, occluded scene: 14 -> 15 of 24 frames right; unoccluded: 23 either way)
    zoom_keep_best: bool = True
    # the first pass on a grid of this fraction of the bundle's (edge.zoom.search_spec): it only has to
    # find the object, the zoom pass poses it at the bundle's scale. Networks of any grid with a zoom
    # pass only (else 1.0 applies)
    search_scale: float = 1.0
    max_side: int = 4096  # frames wider or taller than this are refused (memory), frame by frame
    min_points: int = 30  # fewer segmented pixels with depth -> not_found
    max_points: int = 2000  # voters per keypoint (evenly subsampled above this)
    # with 2 or more blobs in the mask (edge.candidates: connected on the grid, split where the
    # depth jumps by more than candidate_gap x the diameter), pose the largest `candidates` of them
    # one by one besides all pixels together, and keep the pose the scene supports best
    # (edge.candidates.blob_rank); the zoom pass centres on the blob kept. 0 or 1: all pixels only.
    candidates: int = 4
    candidate_gap: float = 0.25
    # blobs wider than this x the diameter are split (edge.candidates.split_wide); 0: never
    split_extent: float = 1.0
    # several instances of one object (a bin of parts): besides the best pose, report up to
    # max_instances - 1 more, one per other blob whose own pose (registered when below the ok
    # threshold) the scene supports (agreement >= instance_min_agreement and coverage >=
    # instance_min_coverage: parts the scene hides do not count, so a right pose covers nearly
    # all) and whose centre is more than instance_separation x the diameter from every pose
    # already kept. 1: one per object.
    max_instances: int = 1
    instance_min_agreement: float = 0.9
    instance_min_coverage: float = 0.8
    instance_separation: float = 0.5
    # below this a pose is low_confidence; None: each bundle's own threshold (manifest
    # confidence.min_confidence, chosen on held-out frames), DEFAULT_MIN_CONFIDENCE without one
    min_confidence: float | None = None
    # an ok pose also explains the surface it would show and shows enough of it: a small patch in
    # view fits wrong poses as closely as the right one (agreement ~1)
    ok_min_coverage: float = 0.9
    # (above the blob rank's VISIBLE_ENOUGH: the half-hidden ok poses were the wrong ones on another
    # renderer, docs/training.md session 18)
    ok_min_visible: float = 0.5
    # an ok pose is also the only answer the scene supports: the registration runs on it too, and so
    # do its turns about the model's principal axes (edge.register.turned_rival: a mug whose handle is
    # hidden); another pose more than a tenth of the diameter away (ADD(-S)) with a support (agreement x
    # coverage) within ok_rival_margin of its own makes it low_confidence (half an object in view
    # can fit a whole one in another pose as well)
    ok_unique: bool = True
    ok_rival_margin: float = 0.04
    # with ok_unique and one instance expected (max_instances 1): a pose elsewhere in the frame, more than
    # instance_separation x the diameter away, ranked within this of the pose's own makes it not ok (a
    # look-alike or a second copy fits as well; Estimator._elsewhere). Wider than ok_rival_margin: the other
    # place's pose is the voted one, not refined or registered
    ok_blob_margin: float = 0.1
    # an ok pose has a depth edge along its outline: above this share of it flush with the scene, the
    # surface the pose lies in fits as well as the object (a box's face laid on the table; edge.outline).
    # 1: off. Parts thinner than twice its tolerance are not checked (flat, they meet their support all round)
    ok_max_flush: float = 0.6
    # an ok pose of a part whose colour the bundle knows (manifest object.colour) shows that colour: above this
    # chromaticity distance between it and the posed pixels' median the pose sits on another thing of the part's
    # shape (edge.colour). Right poses on renders: at most 0.032; poses on look-alikes: 0.2 and more. 1: off
    ok_max_colour: float = 0.1
    inlier_distance: float = 0.01  # metres, for the confidence
    sensor: str = "none"  # depth noise model widening inlier_distance with distance (edge.sensors)
    voxel_size: float = 0.005
    icp_points: int = 800
    icp_iterations: int = 12
    icp_max_distance: float = 0.1  # first pair threshold, fraction of the diameter
    icp_dilate_px: int = 8  # segmentation dilation at 640 px width
    providers: list[str] | None = None


@dataclass(frozen=True)
class _Grid:
    """The grid a pose's figures (coverage, visible share, colour, outline, registration support)
    are read on: depth (h,w) metres, its intrinsics K (3,3), and its colour (h,w,3) uint8, or None
    when the colour is not read (Estimator._colour)."""
    depth: np.ndarray
    K: np.ndarray
    rgb: np.ndarray | None = None


@dataclass(frozen=True)
class _Pass:
    """One network pass: its outputs (edge.infer), its own grid (the nearest frame depth of each
    output pixel and that grid's K), its zoom window (None: the first pass, on the whole frame) and
    the grid its poses are judged on: its own, or for a zoom pass the whole frame at the window's
    scale (edge.zoom.whole_frame)."""
    outputs: list
    grid: _Grid
    window: zoom.Window | None
    judge: _Grid


@dataclass
class _Hypothesis:
    """A pose from one pass (first or zoomed) with what ICP and the result need."""
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    keypoints: np.ndarray | None = None
    scores: np.ndarray | None = None
    points: np.ndarray | None = None
    masks: list = field(default_factory=list)
    n_points: int = 0
    window: zoom.Window | None = None
    confidence: float = 0.0
    reason: str = ""  # set when the pass found too few points (no pose)
    grid: _Grid | None = None  # the grid its figures are read on (its pass's judge)
    region: np.ndarray | None = None  # the blob posed (grid bool mask); None: every segmented pixel
    candidate: int = -1
    n_candidates: int = 0
    coverage: float | None = None
    visible: float | None = None
    registered: bool = False
    rival: float = 0.0  # PoseResult.rival
    colour: float | None = None  # PoseResult.colour, once (Estimator._colour)

    @property
    def support(self) -> float:
        """Against other poses of the same pixels (edge.candidates.support)."""
        return candidates.support(self.confidence, self.coverage or 0.0)

    @property
    def rank(self) -> float:
        """Against poses of other blobs or passes (edge.candidates.blob_rank)."""
        return candidates.blob_rank(self.confidence, self.coverage or 0.0, self.visible or 0.0)


class FrameInputError(ValueError):
    """A frame the estimator cannot use (shape, dtype, NaN, no depth)."""


def ok_threshold(bundle: Bundle, cfg: EstimatorConfig) -> float:
    """The min_confidence that makes a pose ok: the config's when set, else the bundle's, else the default."""
    if cfg.min_confidence is not None:
        return float(cfg.min_confidence)
    return DEFAULT_MIN_CONFIDENCE if bundle.min_confidence is None else bundle.min_confidence


def check_frame(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, max_side: int | None = None) -> np.ndarray:
    """Validate one frame; returns K as float64. Raises FrameInputError with the reason."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise FrameInputError(f"colour must be (H,W,3), got {getattr(rgb, 'shape', type(rgb))}")
    if max_side is not None and max(rgb.shape[:2]) > max_side:
        raise FrameInputError(f"frame {rgb.shape[1]}x{rgb.shape[0]} px is over the {max_side} px cap per side "
                              f"(--max-side)")
    if rgb.dtype != np.uint8:
        raise FrameInputError(f"colour must be uint8, got {rgb.dtype}")
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2:
        raise FrameInputError(f"depth must be (H,W), got {getattr(depth_m, 'shape', type(depth_m))}")
    if depth_m.dtype.kind != "f":
        raise FrameInputError(f"depth must be float metres, got {depth_m.dtype}")
    if depth_m.shape != rgb.shape[:2]:
        raise FrameInputError(f"depth {depth_m.shape} and colour {rgb.shape[:2]} differ in size")
    if not np.all(np.isfinite(depth_m)):
        raise FrameInputError("depth contains NaN or inf")
    if not np.any(depth_m > 0):
        raise FrameInputError("depth has no valid pixel (all zero)")
    try:
        return geometry.check_intrinsics(K)
    except ValueError as e:
        raise FrameInputError(str(e)) from None


class ObjectModel:
    """A bundle with its sessions and what the estimator precomputes for it."""

    def __init__(self, bundle: Bundle, cfg: EstimatorConfig, several: bool = False, pool: dict | None = None):
        self.bundle = bundle
        self.min_confidence = ok_threshold(bundle, cfg)
        self.networks = BundleNetworks(bundle, threads=cfg.threads, several=several, providers=cfg.providers,
                                       pool=pool)
        self.surface = icp.model_surface(bundle.model_points)
        self.rival_points = bundle.model_points[voting.subsample(len(bundle.model_points), register.RIVAL_POINTS)]
        self.centre = bundle.model_points.mean(0).astype(np.float64)
        self.spacing = outline.point_spacing(self.surface.points, self.surface.tree)
        # the outline check needs a part that stands off its support (EstimatorConfig.ok_max_flush)
        self.stands_off = geometry.principal_extents(bundle.model_points)[-1] >= 2 * outline.TOLERANCE * cfg.inlier_distance
        # the grids every frame uses: the first pass's (search_scale for networks of any grid with a zoom
        # pass, else the bundle's) and the zoom pass's square (None: the first pass's size)
        zooms = cfg.zoom != "off" and bundle.zoom is not None
        self.scale = cfg.search_scale if zooms and self.networks.dynamic else 1.0
        self.first = zoom.search_spec(bundle.input, self.scale)
        self.zoom_grid = zoom.grid_side(bundle.zoom, bundle.input) if zooms and self.networks.dynamic else None


@dataclass
class Prepared:
    """A frame after its whole-frame network pass (Estimator.prepare), for Estimator.finish.

    K: the checked intrinsics (None when the frame was refused); error: the refusal
    ("bad frame: ...", every object gets it). passes: per object, its network outputs or the
    exception its preprocessing or network raised; timings: per object, the seconds they took.
    """
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray | None
    error: str = ""
    passes: list = field(default_factory=list)
    timings: list = field(default_factory=list)


class Estimator:
    """Poses of every bundle's object in a frame."""

    def __init__(self, bundles: list[Bundle], config: EstimatorConfig | None = None):
        if not bundles:
            raise ValueError("need at least one bundle")
        self.config = config or EstimatorConfig()
        lo, hi = zoom.SEARCH_SCALES
        if not lo <= self.config.search_scale <= hi:
            raise ValueError(f"search_scale must be in [{lo:g}, {hi:g}], got {self.config.search_scale}")
        if self.config.register not in register.MODES:
            raise ValueError(f"register must be one of {', '.join(register.MODES)}, got {self.config.register!r}")
        if self.config.zoom not in zoom.MODES:
            raise ValueError(f"zoom must be one of {', '.join(zoom.MODES)}, got {self.config.zoom!r}")
        if self.config.object_threads < 1:
            raise ValueError(f"object_threads must be >= 1, got {self.config.object_threads}")
        # no spinning with more than one session in the process (per-keypoint nets, several objects)
        several = len({session_key(n) for b in bundles for n in b.networks}) > 1 or not self.config.spinning
        pool: dict = {}  # objects of one multi-object bundle share its network's session
        self.objects = [ObjectModel(b, self.config, several, pool) for b in bundles]
        self._posers = None  # the threads of config object_threads, made on the first frame that needs them

    def warm_up(self) -> None:
        """Load the numba kernels and run each session once, so the first frame is not slow."""
        voting.warm_up()
        radial_fit.warm_up()
        cells.warm_up()
        for obj in self.objects:
            if self.config.register != "off" or self.config.refine:
                register.warm_up(obj.surface, obj.bundle.diameter)
            b = obj.bundle
            shapes = {(b.input.height, b.input.width), (obj.first.height, obj.first.width)}  # first runs plan memory
            if obj.zoom_grid:
                shapes.add((obj.zoom_grid, obj.zoom_grid))
            for h, w in shapes:
                obj.networks.run(np.zeros((1, b.input.num_channels, h, w), np.float32), grid=(h, w))

    @property
    def bundles(self) -> list[Bundle]:
        return [o.bundle for o in self.objects]

    def estimate(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> list[PoseResult]:
        """rgb (H,W,3) uint8 RGB, depth_m (H,W) float32 metres (0 = none), K (3,3).

        Returns one PoseResult per bundle, in bundle order; with config max_instances > 1,
        each bundle's further instances follow its first (instance 1, 2, ...).
        The same as finish(prepare(rgb, depth_m, K)).
        """
        return self.finish(self.prepare(rgb, depth_m, K))

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> "Prepared":
        """The frame's check, preprocessing and whole-frame network pass of every object: the part
        of estimate() that is mostly onnxruntime, which a second thread can run for the next frame
        while finish() poses this one (edge.loop.ahead). Never raises for a bad frame or a failed
        stage: finish() reports them."""
        try:
            K = check_frame(rgb, depth_m, K, self.config.max_side)
        except FrameInputError as e:
            return Prepared(rgb, depth_m, None, f"bad frame: {e}")
        p = Prepared(rgb, depth_m, K)
        tensors: dict = {}  # bundles with the same input spec share the preprocessing
        raw: dict = {}  # and objects of one network share its whole-frame pass (edge.infer.NetworkSession)
        for obj in self.objects:
            tm: dict = {}
            try:
                first: list | Exception = self._first_pass(obj, rgb, depth_m, K, tensors, raw, tm)
            except Exception as e:  # noqa: BLE001 - one object's failure must not stop the others
                first = e
            p.passes.append(first)
            p.timings.append(tm)
        return p

    def finish(self, p: "Prepared") -> list[PoseResult]:
        """The poses of a prepared frame (prepare): everything after the whole-frame network pass."""
        if p.error:
            return [PoseResult(o.bundle.obj_id, o.bundle.name, ERROR, p.error) for o in self.objects]
        jobs = list(zip(self.objects, p.passes, p.timings))
        if self.config.object_threads > 1 and self.config.vote_threads == 1 and len(jobs) > 1:
            if self._posers is None:
                from concurrent.futures import ThreadPoolExecutor

                self._posers = ThreadPoolExecutor(self.config.object_threads, thread_name_prefix="pose")
            parts = list(self._posers.map(lambda job: self._finish_object(p, *job), jobs))
        else:
            parts = [self._finish_object(p, *job) for job in jobs]
        return [r for part in parts for r in part]

    def _finish_object(self, p: "Prepared", obj: ObjectModel, first, tm: dict) -> list[PoseResult]:
        """One object's results of a prepared frame: its first instance, then any further ones."""
        numba.set_num_threads(max(1, min(self.config.vote_threads, numba.config.NUMBA_NUM_THREADS)))
        res = PoseResult(obj.bundle.obj_id, obj.bundle.name, ERROR)
        res.timings.update({st: 0.0 for st in STAGES})
        res.timings.update(tm)  # what the first pass measured, also when it failed
        try:
            if isinstance(first, Exception):
                raise first
            more = self._estimate_one(obj, p.rgb, p.depth_m, p.K, first, res)
        except Exception as e:  # noqa: BLE001 - one object's failure must not stop the loop
            res.status, res.reason = ERROR, f"{type(e).__name__}: {e}"
            res.R = res.t = None
            more = []
        return [res, *more]

    def _first_pass(self, obj: ObjectModel, rgb, depth_m, K, tensors: dict, raw: dict, tm: dict) -> list:
        """obj's network outputs on the whole frame (its first pass's grid); tm gets the preprocess
        and infer seconds as each ends."""
        key = obj.first
        t0 = time.perf_counter()
        if key not in tensors:
            tensors[key] = preprocess(rgb, key, depth_m=depth_m, K=K)
        t1 = time.perf_counter()
        tm["preprocess"] = t1 - t0
        outputs = obj.networks.run(tensors[key], raw.setdefault(key, {}), grid=(key.resize_height, key.resize_width))
        tm["infer"] = time.perf_counter() - t1
        return outputs

    def _estimate_one(self, obj: ObjectModel, rgb, depth_m, K, outputs: list, res: PoseResult) -> list[PoseResult]:
        """Fills res from obj's first-pass outputs (timings as each stage ends, so a failure keeps
        what was measured); returns the further instances (empty unless config max_instances > 1)."""
        b, cfg = obj.bundle, self.config
        tm = res.timings
        key = obj.first  # the first pass's grid
        hw = (key.resize_height, key.resize_width)

        # output grid: nearest depth sample per output pixel and K of that grid
        rows, cols = output_to_frame_pixels(hw, depth_m.shape)
        coloured = b.colour is not None and cfg.ok_max_colour < 1  # the pass grids' colour is read (_colour)
        grid = _Grid(depth_m[rows][:, cols], scale_intrinsics(K, hw, depth_m.shape),
                     rgb[rows][:, cols] if coloured else None)
        first = _Pass(outputs, grid, None, grid)  # its poses are judged on its own grid
        blobs = self._blobs(obj, first, tm)
        h_first = None
        first_found: list[_Hypothesis] = []  # the first pass's poses (all pixels, and each blob alone)
        zoom_found: list[_Hypothesis] = []
        window = None
        done: dict = {}  # hypothesis id -> its registration: the kept pose may be one of the blobs' too
        if cfg.zoom != "off" and b.zoom is not None:
            seg = outputs[0].seg > b.seg_threshold
            if len(blobs) > 1 or cfg.zoom == "auto":  # the scene picks a blob first, and the zoom looks closer at it
                h_first, first_found = self._pass(obj, first, blobs, tm)
                if h_first.region is not None:
                    seg = h_first.region
            if cfg.zoom == "always" or not self._trusted(obj, h_first, tm, done):
                window = zoom.zoom_window(seg, depth_m.shape, key, b.zoom, scale=obj.scale, grid=obj.zoom_grid)
        if window is not None:
            t2a = time.perf_counter()  # the first pass's poses before this counted in their own stages
            zoomed_input = zoom.preprocess_window(rgb, b.input, window, depth_m=depth_m, K=K)
            t2b = time.perf_counter()
            tm["preprocess"] += t2b - t2a
            zoomed = obj.networks.run(zoomed_input, grid=(window.h, window.w))
            tm["infer"] += time.perf_counter() - t2b
            rows, cols, inside = window.frame_pixels(depth_m.shape)
            whole = zoom.whole_frame(window, depth_m.shape)
            judge = _Grid(whole.sample(depth_m), whole.intrinsics(K), whole.sample(rgb) if coloured else None)
            second = _Pass(zoomed, _Grid(np.where(inside, depth_m[rows][:, cols], np.float32(0)), window.intrinsics(K)),
                           window, judge)
            h_zoom, zoom_found = self._pass(obj, second, self._blobs(obj, second, tm), tm)
            hyps = [h_zoom]
            # both passes give a pose; the scene decides (zoom wins ties)
            if cfg.zoom_keep_best:
                if h_first is None:
                    h_first, first_found = self._pass(obj, first, blobs, tm)
                hyps.append(h_first)
        else:
            if h_first is None:
                h_first, first_found = self._pass(obj, first, blobs, tm)
            hyps = [h_first]

        found = [h for h in hyps if h.reason == ""]
        if not found:
            res.n_points = max(h.n_points for h in hyps)
            res.status, res.reason = NOT_FOUND, hyps[0].reason
            return []
        if any(x.n_candidates > 1 for x in found):  # candidates were compared: the passes compare alike
            h = max(found, key=lambda x: self._rank(obj, x))
        else:
            h = max(found, key=lambda x: x.confidence)  # max keeps the first of equals: the zoom pass
        tm["icp"] = 0.0
        h = self._register(obj, h, tm, done)
        h = self._registered_rank(obj, h, zoom_found + first_found, tm, done)
        if cfg.ok_unique and cfg.max_instances == 1 and not h.rival:
            h = replace(h, rival=self._elsewhere(obj, h, zoom_found + first_found))
        self._fill(obj, h, depth_m, K, res)
        blob_hyps = [x for x in first_found if x.candidate >= 0]  # the first pass's single blobs
        return self._instances(obj, h, blob_hyps, depth_m, K, tm, done) if cfg.max_instances > 1 else []

    def _fill(self, obj: ObjectModel, h: "_Hypothesis", depth_m, K, res: PoseResult) -> None:
        """res from hypothesis h: its pose (ICP-refined when configured), confidence and status."""
        cfg = self.config
        res.keypoints, res.vote_scores, res.n_points = h.keypoints, h.scores, h.n_points
        res.zoom = h.window.zoom if h.window is not None else 1.0
        res.n_candidates, res.candidate, res.coverage, res.visible = h.n_candidates, h.candidate, h.coverage, h.visible
        res.registered, res.rival = h.registered, h.rival
        R, t, res.confidence = h.R, h.t, h.confidence
        if cfg.icp:
            t4 = time.perf_counter()
            R, t, res.icp_applied = self._refine(obj, depth_m, K, h.masks, h.window, h.points, R, t)
            if res.icp_applied:
                res.confidence = surface_agreement(h.points, obj.surface, R, t, cfg.inlier_distance, cfg.sensor)
            res.timings["icp"] = res.timings.get("icp", 0.0) + time.perf_counter() - t4
        res.R, res.t = R, t
        if res.icp_applied:
            res.coverage, res.visible = candidates.coverage(h.points, obj.surface, R, t, h.grid.K, h.grid.depth,
                                                            cfg.inlier_distance, cfg.sensor)
        else:
            self._cover(obj, h)
            res.coverage, res.visible = h.coverage, h.visible
        if obj.bundle.colour is not None and cfg.ok_max_colour < 1:
            res.colour = self._colour(obj, replace(h, R=R, t=t, colour=None) if res.icp_applied else h)
        shade = float("nan") if res.colour is None else res.colour
        res.reason = self.distrust(obj, res.confidence, res.coverage, res.visible, h.rival, colour=shade)
        if not res.reason and cfg.ok_unique and cfg.register != "off":  # the last rival search, for an ok pose
            t5 = time.perf_counter()
            support, gap = register.turned_rival(h.points, obj.surface, obj.bundle.diameter, R, t, h.grid.K,
                                                 h.grid.depth, cfg.inlier_distance, cfg.sensor, obj.bundle.symmetric)
            res.rival = self._rival(candidates.support(res.confidence, res.coverage), support, gap)
            res.timings["register"] = res.timings.get("register", 0.0) + time.perf_counter() - t5
            res.reason = self.distrust(obj, res.confidence, res.coverage, res.visible, res.rival, colour=shade)
        if not res.reason and obj.stands_off and cfg.ok_max_flush < 1:  # the last figure, for an ok pose only
            res.flush = outline.flush(obj.surface.points, obj.spacing, obj.bundle.diameter, R, t, h.grid.K,
                                      h.grid.depth, cfg.inlier_distance, cfg.sensor)
            res.reason = self.distrust(obj, res.confidence, res.coverage, res.visible, res.rival, res.flush, shade)
        res.status = LOW_CONFIDENCE if res.reason else OK

    def distrust(self, obj: ObjectModel, confidence: float, coverage: float, visible: float,
                 rival: float = 0.0, flush: float = 0.0, colour: float = 0.0) -> str:
        """Why a pose with these figures is not ok ('' when it is): the one ok rule.

        rival: the distance (metres) of another pose the scene supports as well (PoseResult.rival);
        flush: the share of its outline flush with the scene (PoseResult.flush); colour: the
        chromaticity distance of its pixels from the part's (PoseResult.colour; NaN passes)."""
        cfg = self.config
        if confidence < obj.min_confidence:
            return (f"{confidence:.0%} of scene points on the posed model "
                    + ("(the bundle's ok threshold was not reached on held-out frames)"
                       if math.isinf(obj.min_confidence) else f"(< {obj.min_confidence:.1%})"))
        if coverage < cfg.ok_min_coverage:
            return (f"the posed pixels explain {coverage:.0%} of the surface the pose shows "
                    f"(< {cfg.ok_min_coverage:.0%}): a partial fit")
        if visible < cfg.ok_min_visible:
            return (f"{visible:.0%} of the posed model's camera-facing surface is in view "
                    f"(< {cfg.ok_min_visible:.0%}): too little seen to trust")
        if rival > 0:
            return f"another pose {rival * 1000:.0f} mm away fits the scene as well: ambiguous"
        if flush > cfg.ok_max_flush:
            return (f"the scene runs on at the posed model's depth around {flush:.0%} of its outline "
                    f"(> {cfg.ok_max_flush:.0%}): the surface it lies in fits as well")
        if colour > cfg.ok_max_colour:
            return (f"the posed pixels' colour is {colour:.2f} from the part's (chromaticity, "
                    f"> {cfg.ok_max_colour:g}): another thing of its shape")
        return ""

    def _trusted(self, obj: ObjectModel, h: "_Hypothesis", tm: dict, done: dict) -> bool:
        """Whether h, refined (config refine), is ok by the rule; if so, and registration would not
        run on it, its refinement is put in done for _register."""
        if h.reason or math.isinf(obj.min_confidence):  # no pose of this object can be ok: nothing to check
            return False
        if self.config.ok_unique and self.config.register != "off":  # the check registers: keep it for _register
            r = self._register(obj, h, tm, done)
            return not self.distrust(obj, r.confidence, r.coverage, r.visible, r.rival, colour=self._colour(obj, r))
        hr = self._refined(obj, h, tm) if self.config.refine else h
        self._cover(obj, hr)
        if self.distrust(obj, hr.confidence, hr.coverage, hr.visible, colour=self._colour(obj, hr)):
            return False
        if self.config.register != "always":
            done[id(h)] = (h, hr)
        return True

    def _register(self, obj: ObjectModel, h: "_Hypothesis", tm: dict, done: dict) -> "_Hypothesis":
        """h (refined on its points with config refine), or the global registration of its pixels
        (edge.register) when the scene supports that more (agreement x coverage); config register
        "auto": only for a pose that is not ok.
        done: this frame's results so far by id(h), so no hypothesis is registered twice."""
        if id(h) not in done:  # (h, its registration): the entry keeps h alive, so ids stay unique
            done[id(h)] = (h, self._registered(obj, h, tm))
        return done[id(h)][1]

    def _registered_rank(self, obj: ObjectModel, h: "_Hypothesis", pool: list, tm: dict,
                         done: dict) -> "_Hypothesis":
        """h, or, when it is not ok and no pose of the pool (every pose the passes found) has a voted
        support of config min_voted_support: every pose of the pool registered, and the one of largest
        rank (h on ties). Radii that do not vote right yet cannot say which blob is the object, but
        the mask's blobs registered can (the peg board's occluded scene: a right pose on 4 of 24
        frames chosen by the votes, 8 chosen after registration)."""
        cfg = self.config
        if cfg.register == "off" or len(pool) < 2 or not self.distrust(obj, h.confidence, h.coverage, h.visible,
                                                                           h.rival, colour=self._colour(obj, h)):
            return h  # an ok pose costs no figure more (the pool's coverage is only needed past here)
        for x in pool:
            self._cover(obj, x)
        if max(x.support for x in pool) >= cfg.min_voted_support:
            return h
        return max([h] + [self._register(obj, x, tm, done) for x in pool], key=lambda x: self._rank(obj, x))

    def _registered(self, obj: ObjectModel, h: "_Hypothesis", tm: dict) -> "_Hypothesis":
        cfg = self.config
        if cfg.refine:
            h = self._refined(obj, h, tm)
        self._cover(obj, h)
        if cfg.register == "off":
            return h
        ok = not self.distrust(obj, h.confidence, h.coverage, h.visible, colour=self._colour(obj, h))
        if ok and cfg.register == "auto" and not cfg.ok_unique:
            return h
        t0 = time.perf_counter()
        try:
            b = obj.bundle
            reg = register.register(h.points, obj.surface, b.diameter, h.grid.K, h.grid.depth,
                                    cfg.inlier_distance, cfg.sensor, hint=(h.R, h.t),
                                    settings=register.RegisterSettings(starts=cfg.register_starts),
                                    symmetric=b.symmetric)
            if reg is None:
                return h
            if reg.support <= h.support or (ok and cfg.register == "auto"):
                # h stays; its rival is the registration's pose, or the registration's own rival
                gap = metrics.add_or_adi(reg.R, reg.t, h.R, h.t, obj.rival_points, b.symmetric)
                if reg.from_hint or gap <= register.RIVAL_DISTANCE * b.diameter:
                    support, gap = reg.rival_support, reg.rival_distance
                else:
                    support = reg.support
                return replace(h, rival=self._rival(h.support, support, gap))
            return replace(h, R=reg.R, t=reg.t, confidence=reg.agreement, coverage=reg.coverage, visible=reg.visible,
                           colour=None, registered=True,
                           rival=self._rival(reg.support, reg.rival_support, reg.rival_distance))
        finally:
            tm["register"] += time.perf_counter() - t0

    def _elsewhere(self, obj: ObjectModel, h: "_Hypothesis", pool: list) -> float:
        """The rival (PoseResult.rival) of h elsewhere in the frame: among the poses the passes found,
        the nearest (ADD(-S)) whose model centre is more than config instance_separation x the diameter
        from h's and whose rank (Estimator._rank: support, visible fraction, colour) is within config
        ok_blob_margin of h's, else 0. With one instance of the object expected (config max_instances 1),
        a second place the object fits as well is a look-alike or a second copy: the depth cannot say
        which one it is. The rank, not the support: a mostly hidden copy's corner fits as well as any
        corner would."""
        cfg, b = self.config, obj.bundle
        here = h.R @ obj.centre + h.t
        least = self._rank(obj, h) - cfg.ok_blob_margin
        gaps = []
        for x in pool:
            if (self._rank(obj, x) >= least
                    and np.linalg.norm(x.R @ obj.centre + x.t - here) > cfg.instance_separation * b.diameter):
                gaps.append(metrics.add_or_adi(x.R, x.t, h.R, h.t, obj.rival_points, b.symmetric))
        return min(gaps, default=0.0)

    def _rival(self, support: float, rival_support: float, gap: float) -> float:
        """gap (PoseResult.rival) when config ok_unique and the rival's support is within
        ok_rival_margin of the pose's own, else 0."""
        cfg = self.config
        return gap if cfg.ok_unique and gap > 0 and rival_support >= support - cfg.ok_rival_margin else 0.0

    def _refined(self, obj: ObjectModel, h: "_Hypothesis", tm: dict) -> "_Hypothesis":
        """h refined on its points (edge.register.refine), kept unless fewer points agree with it."""
        t0 = time.perf_counter()
        cfg = self.config
        R, t = register.refine(h.points, obj.surface, obj.bundle.diameter, h.R[None], h.t[None])
        a = surface_agreement(h.points, obj.surface, R[0], t[0], cfg.inlier_distance, cfg.sensor)
        tm["refine"] += time.perf_counter() - t0
        return h if a < h.confidence else replace(h, R=R[0], t=t[0], confidence=a, coverage=None, visible=None,
                                                  colour=None)

    def _instances(self, obj: ObjectModel, best: "_Hypothesis", blob_hyps: list, depth_m, K,
                   tm: dict, done: dict) -> list[PoseResult]:
        """The further instances: the first pass's single-blob poses (refined, and registered when
        not ok) the scene supports (agreement and coverage, config instance_min_*), best ranked
        first, each more than instance_separation x the diameter (model centres) from every pose
        kept before it.
        Their timings are in instance 0's (the stages ran once for all)."""
        cfg, b = self.config, obj.bundle
        centre = obj.centre
        kept = [best.R @ centre + best.t]
        out: list[PoseResult] = []
        blob_hyps = [self._register(obj, h, tm, done) for h in blob_hyps]
        for h in sorted(blob_hyps, key=lambda x: -self._rank(obj, x)):
            if len(out) + 1 >= cfg.max_instances:
                break
            if (h.confidence < cfg.instance_min_agreement or (h.coverage or 0.0) < cfg.instance_min_coverage
                    or self._colour(obj, h) > cfg.ok_max_colour):  # another thing of the part's shape
                continue
            c = h.R @ centre + h.t
            if min(float(np.linalg.norm(c - k)) for k in kept) <= cfg.instance_separation * b.diameter:
                continue
            kept.append(c)
            r = PoseResult(b.obj_id, b.name, ERROR, instance=len(out) + 1)
            self._fill(obj, h, depth_m, K, r)
            tm["icp"] += r.timings.pop("icp", 0.0)
            out.append(r)
        return out

    def _blobs(self, obj: ObjectModel, ps: _Pass, tm: dict) -> list[np.ndarray]:
        """The candidate blobs of one pass's masks (edge.candidates), largest first; [] when switched off."""
        cfg = self.config
        if cfg.candidates <= 1:
            return []
        t0 = time.perf_counter()
        seg = ps.outputs[0].seg > obj.bundle.seg_threshold
        for o in ps.outputs[1:]:
            seg = seg | (o.seg > obj.bundle.seg_threshold)
        d = obj.bundle.diameter
        found = candidates.blobs(seg, ps.grid.depth, ps.grid.K, cfg.candidate_gap * d, cfg.min_points,
                                 max_extent=cfg.split_extent * d if cfg.split_extent > 0 else None)
        tm["vote"] += time.perf_counter() - t0
        return found

    def _pass(self, obj: ObjectModel, ps: _Pass, blobs: list, tm: dict) -> tuple["_Hypothesis", list["_Hypothesis"]]:
        """One pass's pose, and every pose it found (the kept one among them). With 2 or more
        blobs, every segmented pixel together and each of the largest config.candidates blobs alone
        are posed, and the pose of largest rank is kept (ties: all pixels together); otherwise all
        pixels together, as without candidates (and no blob poses)."""
        whole = self._hypothesis(obj, ps, tm)
        whole.n_candidates = len(blobs)
        if len(blobs) < 2 or whole.reason:
            return whole, [] if whole.reason else [whole]
        hyps = [whole] + [self._hypothesis(obj, ps, tm, region=m, candidate=i)
                          for i, m in enumerate(blobs[:self.config.candidates])]
        found = [h for h in hyps if h.reason == ""]
        for h in found:
            h.n_candidates = len(blobs)
        return max(found, key=lambda h: self._rank(obj, h)), found

    def _cover(self, obj: ObjectModel, h: "_Hypothesis") -> None:
        """h.coverage and h.visible, once (edge.candidates.coverage)."""
        if h.coverage is None:
            cfg = self.config
            h.coverage, h.visible = candidates.coverage(h.points, obj.surface, h.R, h.t, h.grid.K, h.grid.depth,
                                                        cfg.inlier_distance, cfg.sensor)

    def _colour(self, obj: ObjectModel, h: "_Hypothesis") -> float:
        """h.colour, once (edge.colour, on h's grid): the chromaticity distance of the pixels h shows from
        the part's colour; NaN (passes every check) when the grid's colour is not read (the bundle knows
        no colour, or config ok_max_colour 1: _estimate_one)."""
        if h.colour is None:
            b, cfg = obj.bundle, self.config
            h.colour = (float("nan") if h.grid.rgb is None else
                        colour.colour_distance(obj.surface, h.R, h.t, h.grid.K, h.grid.rgb, h.grid.depth,
                                               b.colour, cfg.inlier_distance, cfg.sensor))
        return h.colour

    def _rank(self, obj: ObjectModel, h: "_Hypothesis") -> float:
        """h.rank against poses of other blobs or passes; a pose without the part's known colour ranks
        below every pose with it (h.rank - 1): it sits on another thing of the part's shape."""
        self._cover(obj, h)
        return h.rank - (1.0 if self._colour(obj, h) > self.config.ok_max_colour else 0.0)

    def _hypothesis(self, obj: ObjectModel, ps: _Pass, tm: dict, region: np.ndarray | None = None,
                    candidate: int = -1) -> "_Hypothesis":
        """One pass's pose: mask -> back-project -> vote -> Horn -> radial fit, and its confidence.

        region: (h,w) bool, pose only the segmented pixels in it (a blob); candidate: its index.
        The pose's figures are read on the pass's judge grid (_Pass, _Hypothesis.grid).
        Adds its time to tm's vote, horn and fit; reason is set (and no pose) when too few points.
        """
        b, cfg = obj.bundle, self.config
        t2 = time.perf_counter()
        scene_kps = np.zeros((3, 3))
        scores = np.zeros(3)
        all_points, masks, n_points = [], [], 0
        votes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # points, radii, keypoint index
        try:
            for o in ps.outputs:
                mask = o.seg > b.seg_threshold
                if region is not None:
                    mask &= region
                masks.append(mask)
                points, pixels = geometry.backproject(ps.grid.depth, ps.grid.K, mask)
                n_points = max(n_points, len(points))
                if len(points) < cfg.min_points:
                    return _Hypothesis(n_points=n_points, window=ps.window, region=region, candidate=candidate,
                                       reason=f"{len(points)} segmented pixels with depth (< {cfg.min_points})")
                radii = o.radius[:, pixels[:, 1], pixels[:, 0]].T.astype(np.float32) * np.float32(b.radius_scale)
                sel = voting.subsample(len(points), cfg.max_points)
                kp, sc = voting.vote_keypoints(points[sel], np.ascontiguousarray(radii[sel]), voxel_size=cfg.voxel_size)
                scene_kps[list(o.keypoints)] = kp
                scores[list(o.keypoints)] = sc
                all_points.append(points)
                pv = points[sel]
                for c, k in enumerate(o.keypoints):
                    votes.append((pv, radii[sel, c], np.full(len(pv), k)))
        finally:
            tm["vote"] += time.perf_counter() - t2
        t3 = time.perf_counter()
        R, t = horn.absolute_orientation(b.keypoints, scene_kps)
        t4 = time.perf_counter()
        tm["horn"] += t4 - t3
        if cfg.radial_fit:
            f = radial_fit.refine_pose(R, t, b.keypoints, *(np.concatenate(v) for v in zip(*votes)),
                                       iterations=cfg.fit_iterations)
            R, t = f.R, f.t
            tm["fit"] += time.perf_counter() - t4
        pts = all_points[0] if len(all_points) == 1 else np.unique(np.concatenate(all_points), axis=0)
        return _Hypothesis(R, t, scene_kps, scores, pts, masks, n_points, ps.window,
                           surface_agreement(pts, obj.surface, R, t, cfg.inlier_distance, cfg.sensor),
                           grid=ps.judge, region=region, candidate=candidate)

    def _refine(self, obj: ObjectModel, depth_m, K, masks, window, seg_points, R, t):
        """ICP on the depth pixels around the segmented object; kept only when the
        segmented points fit the model better afterwards (no ground truth)."""
        cfg, b = self.config, obj.bundle
        scene = self._icp_scene(depth_m, K, masks, window, R, t, b)
        if len(scene) < cfg.min_points:
            return R, t, False
        r = icp.refine(scene, obj.surface, R, t, max_distance=cfg.icp_max_distance * b.diameter,
                       iterations=cfg.icp_iterations)
        if not np.isfinite(r.rms) or np.linalg.norm(r.t - t) > 0.25 * b.diameter:
            return R, t, False
        before = fit_residual(seg_points, obj.surface, R, t)
        after = fit_residual(seg_points, obj.surface, r.R, r.t)
        return (r.R, r.t, True) if after <= before else (R, t, False)

    def _icp_scene(self, depth_m, K, masks, window, R, t, b: Bundle) -> np.ndarray:
        """Full-resolution depth points in the dilated segmentation, near the posed model's depth."""
        H, W = depth_m.shape
        seg = np.zeros(masks[0].shape, np.uint8)
        for m in masks:
            seg |= m.astype(np.uint8)
        if window is None:
            seg = cv2.resize(seg, (W, H), interpolation=cv2.INTER_NEAREST)
        else:  # the zoomed grid back onto the frame
            seg = cv2.warpAffine(seg, window.affine, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
        r = max(1, int(round(self.config.icp_dilate_px * W / 640)))
        seg = cv2.dilate(seg, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
        zc = float((R @ b.model_points.mean(0) + t)[2])
        roi = seg & (depth_m > zc - b.diameter) & (depth_m < zc + b.diameter)
        pts, _ = geometry.backproject(depth_m, K, roi)
        return pts[voting.subsample(len(pts), self.config.icp_points)]


def fit_residual(points: np.ndarray, surface: icp.ModelSurface, R: np.ndarray, t: np.ndarray,
                 keep: float = 0.8) -> float:
    """Trimmed mean distance (the best `keep` fraction) of camera-frame points to the posed model points."""
    if len(points) == 0:
        return float("inf")
    d, _ = surface.tree.query((np.asarray(points, np.float64) - t) @ R)
    d = np.sort(d)[:max(1, int(keep * len(d)))]
    return float(d.mean())


def surface_agreement(points: np.ndarray, surface: icp.ModelSurface, R: np.ndarray, t: np.ndarray,
                      distance: float, sensor: str = "none") -> float:
    """Fraction of camera-frame points within ``distance`` of the posed model points
    (edge.candidates.agreement_many, one pose)."""
    return float(candidates.agreement_many(points, surface, np.asarray(R)[None], np.asarray(t)[None],
                                           distance, sensor)[0])
