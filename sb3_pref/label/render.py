"""Segment renderers: MuJoCo scenes rendered offscreen (MetaWorld replays, recorded DMControl / gymnasium MuJoCo
physics states), or a trajectory plot for any dataset.

A renderer maps a segment ``(episode, start, length)`` of a bound ``OfflineDataset`` to frames
``(length, height, width, 3) uint8``. ``render_pair`` writes a pair side by side to a GIF or MP4.

MetaWorld datasets store observations, not simulator states, so ``MetaWorldRenderer`` rebuilds the
scene: it recovers the task's random vector (object and goal positions) from the episode's first
observation by Gauss-Newton on the env's own reset, then replays the recorded actions from the episode
start (MuJoCo is deterministic). It checks the replayed hand and object positions against the recorded
observations; a segment whose replay drifts more than ``max_drift`` falls back to the trajectory plot.

DMControl and gymnasium MuJoCo datasets collected by ``collect_dataset`` store the physics state at every step
(``physics_states``, layout in ``metadata["physics_state"]``), so ``PhysicsRenderer`` needs no fit and no replay of
actions: it restores each step's state in a fresh env of the same task and renders it.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.make import make_env
from sb3_pref.envs.physics import physics_access
from sb3_pref.utils import DataError, atomic_path, close_at_exit

# MuJoCo picks its GL backend when first imported: on a machine without a display use OSMesa (CPU).
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")

RENDERERS = ("auto", "plot", "mujoco")
METAWORLD_DEFAULT_CAMERA = "corner"  # the CLI's --camera default; other suites use their own default view


def _ensure_offscreen_gl() -> None:
    """Use OSMesa when MuJoCo was imported (by another module) before MUJOCO_GL was set, and there is no display."""
    from mujoco import gl_context

    headless = sys.platform.startswith("linux") and not os.environ.get("DISPLAY")
    if headless and os.environ.get("MUJOCO_GL") == "osmesa" and getattr(gl_context, "_MUJOCO_GL", "") != "osmesa":
        from mujoco.osmesa import GLContext

        gl_context.GLContext = GLContext
        gl_context._MUJOCO_GL = "osmesa"


class TrajectoryRenderer:
    """Fallback for any dataset: the path of the first two observation dimensions, drawn up to each step.

    Both panes of a pair share the axes (fixed from the whole dataset), so positions compare across segments.
    With a 1-d observation the plot is observation against time.
    """

    name = "plot"

    def __init__(self, dataset: OfflineDataset, width: int = 160, height: int = 160, dims: tuple[int, int] = (0, 1)) -> None:
        self.dataset = dataset
        self.width = int(width)
        self.height = int(height)
        self.dims = dims if dataset.obs_dim >= 2 else (0,)
        xy = dataset.observations[:, list(self.dims)].astype(np.float64)
        lo, hi = np.percentile(xy, 0.5, axis=0), np.percentile(xy, 99.5, axis=0)
        pad = np.maximum((hi - lo) * 0.08, 1e-6)
        lo, hi = lo - pad, hi + pad
        if len(self.dims) == 1:  # x axis = time within the segment, in [0, 1]
            lo, hi = np.array([0.0, lo[0]]), np.array([1.0, hi[0]])
        self.lo_, self.hi_ = lo, hi
        self.note = ""

    def _to_px(self, pts: np.ndarray) -> np.ndarray:
        m = 8
        u = (pts - self.lo_) / (self.hi_ - self.lo_)
        x = m + np.clip(u[:, 0], 0, 1) * (self.width - 2 * m)
        y = self.height - m - np.clip(u[:, 1], 0, 1) * (self.height - 2 * m)
        return np.stack([x, y], axis=1)

    def render(self, episode: int, start: int, length: int) -> np.ndarray:
        rows = self.dataset.segment_indices(np.array([episode]), np.array([start]), length)[0]
        vals = self.dataset.observations[rows][:, list(self.dims)].astype(np.float64)
        if len(self.dims) == 1:
            vals = np.stack([(np.arange(length) + 0.5) / length, vals[:, 0]], axis=1)
        px = self._to_px(vals)
        frames = np.empty((length, self.height, self.width, 3), dtype=np.uint8)
        base = Image.new("RGB", (self.width, self.height), (250, 250, 247))
        d = ImageDraw.Draw(base)
        d.rectangle([4, 4, self.width - 5, self.height - 5], outline=(190, 190, 190))
        d.line([tuple(p) for p in px.tolist()], fill=(200, 200, 210), width=2)
        for k in range(length):
            img = base.copy()
            d = ImageDraw.Draw(img)
            if k:
                d.line([tuple(p) for p in px[: k + 1].tolist()], fill=(40, 90, 200), width=3)
            x, y = px[k]
            d.ellipse([x - 5, y - 5, x + 5, y + 5], fill=(220, 60, 40), outline=(90, 20, 10))
            d.text((8, 6), f"t={k}", fill=(80, 80, 80))
            frames[k] = np.asarray(img)
        return frames


def metaworld_env_name(name: Any, suite: Any = None) -> str | None:
    """The MetaWorld v3 id for a dataset's env name (``box-close``, ``metaworld/box-close-v2``...), else ``None``.

    A dataset whose metadata names another ``suite`` is not MetaWorld (this skips importing metaworld for it).
    """
    if not isinstance(name, str) or not name or (suite is not None and suite != "metaworld"):
        return None
    short = name.split("/")[-1].lower().replace("_", "-")
    for prefix in ("metaworld-", "meta-world-", "mw-"):
        if short.startswith(prefix):
            short = short[len(prefix) :]
    for suffix in ("-v1", "-v2", "-v3"):
        if short.endswith(suffix):
            short = short[: -len(suffix)]
    try:
        import metaworld  # noqa: F401
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    except Exception:
        return None
    full = short + "-v3"
    return full if full in ALL_V3_ENVIRONMENTS else None


class _Rejected(Exception):
    """The env's reset rejected a random vector (it resamples when objects overlap)."""


class MetaWorldRenderer:
    """MetaWorld scenes rebuilt by replaying recorded actions from the episode start (see the module docstring).

    :param camera: a MetaWorld camera. The ``corner`` cameras are rolled 180 degrees in MetaWorld's model (their up
        axis points down), so their images come out upside down; they are rotated 180 degrees (not just flipped
        vertically, which would mirror the scene). The roll is read from the camera's frame, not from its name.
    :param max_drift: largest hand/object position error (metres) accepted before falling back to the plot
    :param quality: ``fast`` (default: no shadows, reflections or multisampling, 7-12x faster with OSMesa on a
        CPU) or ``full`` (MuJoCo's defaults)
    """

    name = "mujoco"

    def __init__(
        self,
        dataset: OfflineDataset,
        env_name: str,
        width: int = 160,
        height: int = 160,
        camera: str = "corner",
        max_drift: float = 0.05,
        seed: int = 0,
        quality: str = "fast",
    ) -> None:
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers Meta-World/MT1)
        import mujoco

        if quality not in ("fast", "full"):
            raise DataError(f"unknown quality {quality!r}; expected 'fast' or 'full'", field="quality")
        if dataset.obs_dim != 39:
            raise DataError(f"MetaWorld observations are 39-d, this dataset has {dataset.obs_dim}", field="observations")
        self.dataset = dataset
        self.width, self.height, self.camera, self.max_drift = int(width), int(height), camera, float(max_drift)
        self._env = gym.make("Meta-World/MT1", env_name=env_name, seed=seed)
        self._env.reset()  # the MT1 wrapper sets a task here; later resets go to the raw env with our task vector
        self._u = self._env.unwrapped
        _ensure_offscreen_gl()
        self.quality = quality
        if quality == "fast":
            self._u.model.vis.quality.offsamples = 0  # read when the GL context is made, so set it first
        self._renderer = mujoco.Renderer(self._u.model, self.height, self.width)
        close_at_exit(self)
        self._flags = (
            {mujoco.mjtRndFlag.mjRND_SHADOW: False, mujoco.mjtRndFlag.mjRND_REFLECTION: False} if quality == "fast" else {}
        )
        try:
            up = self._u.data.camera(camera).xmat.reshape(3, 3)[:, 1]
        except KeyError as exc:
            cams = [self._u.model.camera(i).name for i in range(self._u.model.ncam)]
            raise DataError(f"unknown camera {camera!r}; MetaWorld has {cams}", field="camera") from exc
        self.upside_down_ = bool(up[2] < 0)
        self._fallback = TrajectoryRenderer(dataset, width, height)
        self._rand_vec_cache: dict[int, np.ndarray] = {}
        self.drift_: dict[tuple[int, int], float] = {}  # (episode, start) -> max position error of the replay
        self.note = ""
        self._lock = threading.Lock()

    # -------------------------------------------------------------- scene recovery
    def _reset_with(self, z: np.ndarray) -> np.ndarray:
        """Reset with task vector ``z[:d]``; ``z[d:]`` is what the reset's first draw returns (see ``_solve_rand_vec``)."""
        d = z.size // 2
        calls = [0]

        def rand_vec() -> np.ndarray:
            calls[0] += 1
            if calls[0] > 8:  # a reset draws it a few times; more means the env's rejection loop spins
                raise _Rejected
            return (z[d:] if calls[0] == 1 else z[:d]).copy()

        self._u._get_state_rand_vec = rand_vec  # instance attribute shadows the method for this reset only
        try:
            obs, _ = self._u.reset()
        finally:
            del self._u._get_state_rand_vec
        return np.asarray(obs, dtype=np.float64)

    def _gauss_newton(
        self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, obs0: np.ndarray, expand: Callable[[np.ndarray], np.ndarray],
        iters: int,
    ) -> tuple[np.ndarray, float]:
        """Damped Gauss-Newton on ``max |reset(expand(x)) - obs0|`` within ``[lo, hi]`` (components with lo == hi fixed)."""
        free = np.flatnonzero(hi > lo)
        f0 = self._reset_with(expand(x))
        err = float(np.abs(f0 - obs0).max())
        eps = 1e-4 * np.maximum(hi - lo, 1e-3)
        for _ in range(iters):
            if err < 1e-6:
                break
            jac = np.zeros((obs0.size, x.size))
            for j in free:
                for sign in (1.0, -1.0):
                    dx = np.zeros_like(x)
                    dx[j] = sign * eps[j]
                    try:
                        jac[:, j] = (self._reset_with(expand(x + dx)) - f0) / dx[j]
                        break
                    except _Rejected:
                        continue
            step, *_ = np.linalg.lstsq(jac, obs0 - f0, rcond=None)
            improved = False
            for scale in (1.0, 0.5, 0.25):  # the largest of these steps that lowers the error
                cand = np.clip(x + scale * step, lo, hi)
                try:
                    f_c = self._reset_with(expand(cand))
                except _Rejected:
                    continue
                e_c = float(np.abs(f_c - obs0).max())
                if e_c < err:
                    x, f0, err, improved = cand, f_c, e_c, True
                    break
            if not improved:
                break
        return x, err

    def _solve_rand_vec(self, obs0: np.ndarray, iters: int = 6, n_first: int = 48) -> np.ndarray:
        """Task vectors ``z = (v, v_first)`` whose reset reproduces ``obs0`` best (Gauss-Newton, finite differences).

        gymnasium's ``reset`` runs MetaWorld's ``reset_model`` twice. When the goal is redrawn on each reset (as our
        collector and PEBBLE do), the first run draws a vector of its own, and some tasks keep model changes from it
        (box-close moves the box body) that the second run's physics sees. So there are two unknowns: first ``v``
        alone (``v_first = v``: exact when the env froze its vector, as plain MT1 does); then, if that is not exact,
        ``v_first`` too, from random starts.
        """
        space = self._u._random_reset_space
        lo, hi = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
        d = lo.size
        # Most tasks draw (object xyz, goal xyz); the observation holds both, slightly offset. Then random starts.
        guesses = [np.concatenate([obs0[4:7], obs0[36:39]])[:d] if d in (3, 6) else (lo + hi) / 2]
        rng = np.random.default_rng(12345)
        guesses += [rng.uniform(lo, hi) for _ in range(20)]
        v = None
        for g in guesses:
            try:
                g = np.clip(g, lo, hi)
                self._reset_with(np.concatenate([g, g]))
                v = g
                break
            except _Rejected:
                continue
        if v is None:
            raise DataError("could not find a task vector that the env accepts", field="observations")
        v, err = self._gauss_newton(v, lo, hi, obs0, lambda x: np.concatenate([x, x]), iters)
        z = np.concatenate([v, v])
        if err > 1e-5:
            lo2, hi2 = np.concatenate([lo, lo]), np.concatenate([hi, hi])
            # search only the components of the first draw that change the observation at all
            f_z = self._reset_with(z)
            matters = np.zeros(d, bool)
            for j in np.flatnonzero(hi > lo):
                probe = z.copy()
                probe[d + j] = lo[j] if abs(z[d + j] - lo[j]) > abs(z[d + j] - hi[j]) else hi[j]
                try:
                    matters[j] = np.abs(self._reset_with(probe) - f_z).max() > 1e-7
                except _Rejected:
                    matters[j] = True
            for _ in range(n_first):
                cand = np.concatenate([v, np.where(matters, rng.uniform(lo, hi), v)])
                try:
                    e_c = float(np.abs(self._reset_with(cand) - obs0).max())
                except _Rejected:
                    continue
                if e_c < err:
                    z, err = cand, e_c
            z, err = self._gauss_newton(z, lo2, hi2, obs0, lambda x: x, iters)
        self.fit_error_ = err
        return z

    # -------------------------------------------------------------- rendering
    def _frame(self) -> np.ndarray:
        self._renderer.update_scene(self._u.data, camera=self.camera)
        for flag, value in self._flags.items():
            self._renderer.scene.flags[flag] = value
        img = self._renderer.render()
        return np.ascontiguousarray(img[::-1, ::-1]) if self.upside_down_ else img.copy()

    def render(self, episode: int, start: int, length: int) -> np.ndarray:
        ds = self.dataset
        ds.segment_indices(np.array([episode]), np.array([start]), length)  # range check
        first = int(ds.episode_starts[episode])
        with self._lock:
            if episode not in self._rand_vec_cache:
                self._rand_vec_cache[episode] = self._solve_rand_vec(ds.observations[first].astype(np.float64))
            obs = self._reset_with(self._rand_vec_cache[episode])
            frames = np.empty((length, self.height, self.width, 3), dtype=np.uint8)
            drift = 0.0
            for t in range(start + length):
                if t >= start:
                    rec = ds.observations[first + t]
                    drift = max(drift, float(np.abs(obs[:3] - rec[:3]).max()), float(np.abs(obs[4:7] - rec[4:7]).max()))
                    frames[t - start] = self._frame()
                if t < start + length - 1:
                    obs, *_ = self._u.step(ds.actions[first + t])
                    obs = np.asarray(obs, dtype=np.float64)
            self.drift_[(int(episode), int(start))] = drift
        if drift > self.max_drift:
            self.note = f"replay drifted {drift:.3f} m on episode {episode}: shown as a trajectory plot"
            return self._fallback.render(episode, start, length)
        return frames

    def close(self) -> None:
        close_at_exit(self, False)
        with self._lock:
            self._renderer.close()
            self._env.close()


class PhysicsRenderer:
    """DMControl and gymnasium MuJoCo scenes rendered from the dataset's recorded physics states.

    It makes the dataset's env (``make_env(metadata["env"], **metadata["env_kwargs"])``), and for each step of a
    segment restores that step's state (then ``mj_forward``) and renders it: the frames are the recorded states
    themselves, not a re-simulation, so they cannot drift.

    :param camera: a camera of the model, by name or index; default: camera 0 for DMControl (the view DMControl
        papers show), the env's own default view for gymnasium MuJoCo (its ``default_camera_config``; a
        ``trackbodyid`` there makes the camera follow that body)
    :param quality: ``fast`` (no shadows, reflections or multisampling) or ``full`` (MuJoCo's defaults)
    """

    name = "mujoco"

    def __init__(
        self,
        dataset: OfflineDataset,
        env_name: str,
        width: int = 160,
        height: int = 160,
        camera: str | int | None = None,
        quality: str = "fast",
    ) -> None:
        import mujoco

        if quality not in ("fast", "full"):
            raise DataError(f"unknown quality {quality!r}; expected 'fast' or 'full'", field="quality")
        recorded = dataset.metadata.get("physics_state")
        if dataset.physics_states is None or not isinstance(recorded, dict):
            raise DataError("the dataset has no recorded physics states", field="physics_states")
        self.dataset = dataset
        self.width, self.height, self.quality = int(width), int(height), quality
        env_kwargs = dataset.metadata.get("env_kwargs")
        self._env = make_env(env_name, **(env_kwargs if isinstance(env_kwargs, dict) else {}))
        try:
            self._env.reset(seed=0)
            access = physics_access(self._env, dataset.metadata.get("suite"))
            if access is None:
                raise DataError(f"env {env_name!r} does not run on MuJoCo here", field="env")
            mine = access.describe()
            if recorded.get("kind") != mine["kind"] or dataset.physics_states.shape[1] != mine["dim"]:
                raise DataError(
                    f"the recorded states ({recorded.get('kind')}, {dataset.physics_states.shape[1]} values) do not fit "
                    f"this env's ({mine['kind']}, {mine['dim']} values): another version of the env?",
                    field="physics_states",
                )
            self._access = access
            model = access.model
            _ensure_offscreen_gl()
            if quality == "fast":
                model.vis.quality.offsamples = 0  # read when the GL context is made, so set it first
            model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
            model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
            self.camera_ = self._camera(camera)
            self._renderer = mujoco.Renderer(model, self.height, self.width)
            close_at_exit(self)
        except BaseException:
            self._env.close()
            raise
        self._flags = (
            {mujoco.mjtRndFlag.mjRND_SHADOW: False, mujoco.mjtRndFlag.mjRND_REFLECTION: False} if quality == "fast" else {}
        )
        self.note = ""
        self._lock = threading.Lock()

    def _camera(self, camera: str | int | None) -> Any:
        """A camera index of the model, or an ``MjvCamera`` (the gymnasium env's default free/tracking view)."""
        import mujoco

        model, data = self._access.model, self._access.data
        names = [model.camera(i).name for i in range(model.ncam)]
        if isinstance(camera, str) and camera.lstrip("-").isdigit():
            camera = int(camera)
        if isinstance(camera, int) and not isinstance(camera, bool):
            if not -1 <= camera < model.ncam:
                raise DataError(f"camera {camera} is out of range [-1, {model.ncam}); the cameras are {names}",
                                field="camera")
            return camera
        if isinstance(camera, str) and camera in names:
            return names.index(camera)
        if camera not in (None, METAWORLD_DEFAULT_CAMERA):
            raise DataError(f"unknown camera {camera!r}; this model has {names} (or an index, -1: free camera)",
                            field="camera")
        if self._access.kind == "dm_control":
            return 0 if model.ncam > 0 else -1
        r = getattr(self._env.unwrapped, "mujoco_renderer", None)
        cam_id = getattr(r, "camera_id", None)
        if isinstance(cam_id, (int, np.integer)) and cam_id >= 0:
            return int(cam_id)
        # as gymnasium's offscreen viewer: a free camera at the geoms' median, then the env's default_camera_config
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(model, cam)
        cam.lookat[:] = np.median(data.geom_xpos, axis=0)
        cam.distance = model.stat.extent
        config = getattr(r, "default_cam_config", None) or {}
        for key, value in config.items():
            if isinstance(value, np.ndarray):
                getattr(cam, key)[:] = value
            else:
                setattr(cam, key, value)
        if cam.trackbodyid >= 0 and "type" not in config:
            cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING  # keep a moving robot in view
        return cam

    def _frame(self) -> np.ndarray:
        self._renderer.update_scene(self._access.data, camera=self.camera_)
        for flag, value in self._flags.items():
            self._renderer.scene.flags[flag] = value
        return self._renderer.render().copy()

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """One frame ``(height, width, 3)`` of a physics state (as stored in ``physics_states``)."""
        with self._lock:
            self._access.set_state(state)
            return self._frame()

    def render(self, episode: int, start: int, length: int) -> np.ndarray:
        rows = self.dataset.segment_indices(np.array([episode]), np.array([start]), length)[0]
        assert self.dataset.physics_states is not None
        frames = np.empty((length, self.height, self.width, 3), dtype=np.uint8)
        with self._lock:
            for k, row in enumerate(rows):
                self._access.set_state(self.dataset.physics_states[row])
                frames[k] = self._frame()
        return frames

    def close(self) -> None:
        close_at_exit(self, False)
        with self._lock:
            self._renderer.close()
            self._env.close()


def physics_env_name(dataset: OfflineDataset) -> str | None:
    """The env to restore the dataset's recorded physics states in (``metadata["env"]``), or ``None`` when the
    dataset has none (collected before they were recorded, MetaWorld, a non-MuJoCo env, imported)."""
    name = dataset.metadata.get("env")
    if dataset.physics_states is None or not isinstance(dataset.metadata.get("physics_state"), dict):
        return None
    return name if isinstance(name, str) and name else None


def make_renderer(
    dataset: OfflineDataset, kind: str = "auto", width: int = 160, height: int = 160, **kwargs: Any
) -> TrajectoryRenderer | MetaWorldRenderer | PhysicsRenderer:
    """``mujoco`` (a MuJoCo scene), ``plot`` (trajectory plot), or ``auto``: MuJoCo when offscreen rendering works
    here and the dataset is a MetaWorld task (replayed) or has recorded physics states (DMControl, gymnasium MuJoCo),
    else the plot.

    ``kwargs`` go to the MuJoCo renderer: ``camera``, ``quality`` (both), ``max_drift``, ``seed`` (MetaWorld only).
    """
    if kind not in RENDERERS:
        raise DataError(f"unknown renderer {kind!r}; expected one of {RENDERERS}", field="renderer")
    if kind == "plot":
        return TrajectoryRenderer(dataset, width, height)
    env_name = metaworld_env_name(dataset.metadata.get("env"), dataset.metadata.get("suite"))
    physics_env = physics_env_name(dataset) if env_name is None else None
    if env_name is None and physics_env is None:
        if kind == "mujoco":
            raise DataError(
                f"no MuJoCo scene renderer for env {dataset.metadata.get('env')!r} (MetaWorld tasks, or datasets with "
                "recorded physics states: DMControl and gymnasium MuJoCo collected by sb3_pref.collect_dataset); "
                "use --renderer plot",
                field="env",
            )
        return TrajectoryRenderer(dataset, width, height)
    try:
        renderer: MetaWorldRenderer | PhysicsRenderer
        if env_name is not None:
            renderer = MetaWorldRenderer(dataset, env_name, width, height, **kwargs)
        else:
            assert physics_env is not None
            own = {k: v for k, v in kwargs.items() if k in ("camera", "quality")}
            renderer = PhysicsRenderer(dataset, physics_env, width, height, **own)
        renderer._frame()  # fails here, not in the worker, when there is no usable GL (e.g. libosmesa6 missing)
        return renderer
    except Exception as exc:
        if kind == "mujoco":
            if isinstance(exc, DataError) and exc.field in ("camera", "quality", "physics_states", "env"):
                raise
            raise DataError(
                f"MuJoCo offscreen rendering failed ({exc}); on CPU machines install libosmesa6 and set MUJOCO_GL=osmesa",
                field="renderer",
            ) from exc
        fallback = TrajectoryRenderer(dataset, width, height)
        fallback.note = f"MuJoCo rendering unavailable ({type(exc).__name__}: {exc}); showing trajectory plots"
        return fallback


def sprite_jpeg(frames: np.ndarray, quality: int = 85) -> bytes:
    """Frames ``(L, H, W, 3)`` laid side by side in one JPEG (the page animates both panes from one clock)."""
    import io

    length, h, w, _ = frames.shape
    sheet = frames.transpose(1, 0, 2, 3).reshape(h, length * w, 3)
    buf = io.BytesIO()
    Image.fromarray(sheet).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def render_pair(
    dataset: OfflineDataset,
    pair: tuple[int, int, int, int] | np.ndarray,
    path: str | os.PathLike,
    segment_length: int = 25,
    renderer: TrajectoryRenderer | MetaWorldRenderer | PhysicsRenderer | str = "auto",
    fps: int = 10,
    width: int = 160,
    height: int = 160,
) -> str:
    """Render a pair ``(episode_1, start_1, episode_2, start_2)`` side by side (left = first) to ``.gif`` or ``.mp4``.

    MP4 needs ``imageio`` with ``imageio-ffmpeg``; GIF needs only Pillow. Written atomically; returns the path.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise DataError(f"unknown video type {ext!r}; use .gif or .mp4", path)
    e1, s1, e2, s2 = (int(x) for x in np.asarray(pair).reshape(4))
    r = make_renderer(dataset, renderer, width, height) if isinstance(renderer, str) else renderer
    try:
        left, right = r.render(e1, s1, segment_length), r.render(e2, s2, segment_length)
    finally:
        if isinstance(renderer, str) and hasattr(r, "close"):
            r.close()  # made here: free its GL context now
    gap = np.full((segment_length, left.shape[1], 6, 3), 255, dtype=np.uint8)
    frames = np.concatenate([left, gap, right], axis=2)
    with atomic_path(path) as tmp:
        if ext == ".gif":
            imgs = [Image.fromarray(f) for f in frames]
            imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
        else:
            try:
                import imageio.v2 as imageio

                with imageio.get_writer(os.fspath(tmp), format="FFMPEG", fps=fps, macro_block_size=2) as w:
                    for f in frames:
                        w.append_data(f)
            except Exception as exc:
                raise DataError(f"writing MP4 failed ({exc}); pip install imageio-ffmpeg, or write a .gif", path) from exc
    return path

