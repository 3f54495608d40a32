"""Episode videos: render the real episode, mark the steps where the gate replans, write mp4 or GIF.

Frames come from the env's own ``rgb_array`` rendering, ``env.render()``,
which is what TorchRL's ``PixelRenderTransform`` calls too. :class:`FrameCapture`
is a TorchRL transform that renders once after every reset and every step and
keeps the frames, with the gate's decision at each step, *beside* the data: the
tensordicts, the specs and the random numbers of the rollout stay as they are,
so a recorded episode is the one that would have run without it. Append it only
to an env built with ``render_mode="rgb_array"`` (``make_env(task,
render_mode="rgb_array")``); an env that records no video carries no part of
this module and renders nothing.

Frame ``t`` of a :class:`Clip` shows the state that the policy acted upon at
step ``t`` (frame 0: right after the reset). The gate's decision at step ``t``
(``("gate", "replan")``, written by :class:`~torchrl_aui.gated.GatedPlanner`)
marks frame ``t``; the last frame, the state after the last action, has no
decision. :func:`mark_frames` draws:

* on a step where the gate replans: a red border and the label ``REPLAN``;
* on any other gated step: the label ``plan age k``: the action executed is
  action ``k`` of a plan made ``k`` steps before (``("plan", "step")``);
* on every frame: the step number ``t`` at the top right, and a timeline along
  the bottom edge with one tick per step of the episode, red where the gate
  replanned, white at the current step.

:func:`write_video` writes frames as ``.mp4`` (this needs ``imageio-ffmpeg``,
the ``video`` extra: ``pip install -e ".[video]"``) or as ``.gif`` (Pillow,
always installed with imageio); :func:`default_formats` is mp4 where it can be
written and GIF elsewhere.

Examples:
    Marks on synthetic frames (three steps, the gate replanned at steps 0 and 2):

    >>> import numpy as np
    >>> frames = np.zeros((4, 48, 64, 3), np.uint8)
    >>> marked = mark_frames(frames, [True, False, True], [0, 1, 0])
    >>> marked.shape, tuple(marked[0, 0, 32]) == REPLAN_COLOUR, tuple(marked[1, 0, 32]) == REPLAN_COLOUR
    ((4, 48, 64, 3), True, False)
"""
from __future__ import annotations

import functools
import importlib.util
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from .. import keys as K

__all__ = [
    "REPLAN_COLOUR", "VIDEO_FORMATS", "Clip", "FrameCapture", "contact_sheet", "default_formats", "env_fps",
    "log_clip", "mark_frame", "mark_frames", "mp4_available", "read_video", "record_episode", "record_rollout",
    "video_name",
    "video_paths", "write_clip", "write_video",
]

REPLAN_COLOUR = (230, 40, 40)
"""RGB of the border, label and timeline ticks of a replanning step."""

VIDEO_FORMATS = ("mp4", "gif")
"""The file formats :func:`write_video` writes, by suffix."""

_LABEL_BG = (40, 40, 40)
_TIMELINE_BG = (70, 70, 70)
_CURSOR = (255, 255, 255)
_MP4_MISSING = ('writing .mp4 needs imageio-ffmpeg, the "video" extra of torchrl_aui: pip install -e ".[video]" '
                '(or pip install imageio-ffmpeg); a .gif needs nothing more')


def mp4_available() -> bool:
    """Whether ``.mp4`` can be written here (``imageio-ffmpeg`` is installed)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def default_formats() -> tuple[str, ...]:
    """``("mp4",)`` where :func:`mp4_available`, else ``("gif",)``."""
    return ("mp4",) if mp4_available() else ("gif",)


@dataclass
class Clip:
    """The frames of one episode and the gate's decision at each step.

    Attributes:
        frames: ``T + 1`` ``[H, W, 3]`` uint8 frames; frame ``t`` shows the state acted upon at step ``t``.
        replan: ``T`` flags, ``("gate", "replan")`` of each step; ``None`` where the policy wrote none
            (random actions).
        plan_step: ``T`` values of ``("plan", "step")`` (the executed action's index in its plan); ``None``
            where absent.
        fps: frames per second of real time (the env's ``render_fps``), or ``None``.
    """

    frames: list[np.ndarray] = field(default_factory=list)
    replan: list[bool | None] = field(default_factory=list)
    plan_step: list[int | None] = field(default_factory=list)
    fps: float | None = None

    @property
    def steps(self) -> int:
        """The steps recorded (one fewer than the frames when the clip starts at a reset)."""
        return len(self.replan)

    @property
    def replans(self) -> int:
        """The steps where the gate replanned."""
        return sum(bool(r) for r in self.replan)

    def without_decisions(self) -> "Clip":
        """A copy with no decision at any step (for an episode of random actions): its frames get no marks."""
        return replace(self, replan=[None] * self.steps, plan_step=[None] * self.steps)

    def marked(self, **kwargs) -> np.ndarray:
        """:func:`mark_frames` of the clip, ``[T + 1, H, W, 3]``."""
        return mark_frames(self.frames, self.replan, self.plan_step, **kwargs)


def _scalar(value, kind):
    if value is None:
        return None
    try:
        return kind(value.reshape(-1)[0].item()) if value.numel() == 1 else None
    except AttributeError:
        return None


class FrameCapture(Transform):
    """A TorchRL transform that renders the env after every reset and step and keeps the frames beside the data.

    Each reset starts a :class:`Clip` in :attr:`clips`; each step appends the
    gate's decision read from the step's input tensordict (``replan_key``,
    ``plan_step_key``) and the frame of the state the step led to. Nothing is
    written into the tensordicts and the specs are unchanged, so the rollout is
    the same with and without it. While switched off (:meth:`switch`) it
    renders nothing. A step taken while no clip is open (it was switched on
    in the middle of an episode) opens one at the state that step led to.

    Args:
        enabled: whether it starts switched on.
        render: the function returning the frame; default: the parent env's
            ``render()`` (a gymnasium env made with ``render_mode="rgb_array"``).
        replan_key, plan_step_key: where the gate's decision and the plan step are read.

    Raises:
        RuntimeError: on the first frame, when the env renders nothing (it was
            built without ``render_mode="rgb_array"``) or not one ``[H, W, 3]`` image.
    """

    def __init__(self, *, enabled: bool = True, render: Callable[[], np.ndarray] | None = None,
                 replan_key=K.GATE_REPLAN, plan_step_key=K.PLAN_STEP):
        super().__init__(in_keys=[], out_keys=[])
        self._enabled = bool(enabled)
        self._render = render
        self.replan_key, self.plan_step_key = replan_key, plan_step_key
        self.clips: list[Clip] = []

    @property
    def enabled(self) -> bool:
        """Whether it renders."""
        return self._enabled

    def switch(self, mode: bool | None = None) -> None:
        """Switches rendering on (``True``), off (``False``), or to the other state (``None``)."""
        self._enabled = (not self._enabled) if mode is None else bool(mode)

    def take(self) -> Clip | None:
        """The first clip with at least one step (``None`` if there is none); empties :attr:`clips`."""
        clip = next((c for c in self.clips if c.steps), None)
        self.clips = []
        return clip

    def _frame(self) -> np.ndarray:
        render = self._render if self._render is not None else self.parent.render
        frame = render()
        if frame is None:
            raise RuntimeError("FrameCapture: the env rendered nothing; build it with render_mode='rgb_array' "
                               "(make_env(task, render_mode='rgb_array'))")
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[-1] not in (3, 4):
            raise RuntimeError(f"FrameCapture: expected one [H, W, 3] image from render(), got shape {frame.shape}")
        if frame.dtype != np.uint8:
            frame = np.clip(frame * 255.0 if np.issubdtype(frame.dtype, np.floating) else frame, 0, 255)
            frame = frame.astype(np.uint8)
        return np.ascontiguousarray(frame[..., :3])

    def _fps(self) -> float | None:
        return env_fps(self.parent, None) if self.parent is not None else None

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._enabled:
            self.clips.append(Clip(frames=[self._frame()], fps=self._fps()))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._enabled:
            if not self.clips:
                self.clips.append(Clip(frames=[self._frame()], fps=self._fps()))
                return next_tensordict
            clip = self.clips[-1]
            flag = _scalar(tensordict.get(self.replan_key, None), bool)
            clip.replan.append(flag)
            clip.plan_step.append(_scalar(tensordict.get(self.plan_step_key, None), int) if flag is not None else None)
            clip.frames.append(self._frame())
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def env_fps(env, default: float | None = 30.0) -> float | None:
    """The env's real-time frame rate, its gymnasium ``metadata["render_fps"]``, or ``default``."""
    try:
        fps = (getattr(env, "metadata", None) or {}).get("render_fps")
    except Exception:  # an env whose attribute lookup fails
        fps = None
    return float(fps) if isinstance(fps, (int, float)) and fps > 0 else default


# ---------------------------------------------------------------------------------------------------- marks
@functools.lru_cache(maxsize=8)
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def _label(draw, xy, text: str, size: int, fill, anchor_right: bool = False) -> None:
    font = _font(size)
    left, top, right, bottom = draw.textbbox((0, 0), text, font=font)
    pad = max(1, size // 5)
    w, h = right - left + 2 * pad, bottom - top + 2 * pad
    x, y = xy
    if anchor_right:
        x -= w
    draw.rectangle([x, y, x + w - 1, y + h - 1], fill=fill)
    draw.text((x + pad - left, y + pad - top), text, font=font, fill=(255, 255, 255))


def mark_frame(frame: np.ndarray, replan: bool | None, *, plan_step: int | None = None, step: int | None = None,
               history: Sequence[bool | None] | None = None, border: int | None = None,
               colour: tuple[int, int, int] = REPLAN_COLOUR, labels: bool = True) -> np.ndarray:
    """A marked copy of one ``[H, W, 3]`` frame.

    Args:
        frame: the image (uint8; a 4th channel is dropped).
        replan: the gate replanned at this step (red border and ``REPLAN``),
            did not (``plan age <plan_step>``), or ``None``: no decision, no mark.
        plan_step: the executed action's index in its plan.
        step: the step number, drawn at the top right (``None``: not drawn).
        history: the whole episode's ``replan`` flags, drawn as a timeline
            along the bottom with ``step`` highlighted (``None``: no timeline).
        border: the border's width in pixels (default ``min(H, W) / 40``, at least 2).
        colour: the replan colour.
        labels: draw the text labels.
    """
    out = np.array(np.asarray(frame)[..., :3], dtype=np.uint8, copy=True)
    H, W = out.shape[:2]
    b = border if border is not None else max(2, round(min(H, W) / 40))
    if replan:
        out[:b], out[-b:], out[:, :b], out[:, -b:] = colour, colour, colour, colour
    if history is not None and len(history):
        s = max(2, round(H / 40))
        y1 = H - b - 1
        y0 = max(0, y1 - s)
        x0, x1 = b + 1, W - b - 1
        out[y0:y1, x0:x1] = _TIMELINE_BG
        n = len(history)
        edges = np.linspace(x0, x1, n + 1).round().astype(int)
        for i, flag in enumerate(history):
            if flag:
                out[y0:y1, edges[i]:max(edges[i + 1], edges[i] + 1)] = colour
        if step is not None and 0 <= step < n:
            out[max(0, y0 - 1):y1, edges[step]:max(edges[step + 1], edges[step] + 1)] = _CURSOR
    if labels and (replan is not None or step is not None):
        from PIL import Image, ImageDraw

        image = Image.fromarray(out)
        draw = ImageDraw.Draw(image)
        size = max(8, round(H / 16))
        m = b + max(1, size // 4)
        if replan is not None:
            text = "REPLAN" if replan else ("plan age ?" if plan_step is None else f"plan age {plan_step}")
            _label(draw, (m, m), text, size, colour if replan else _LABEL_BG)
        if step is not None:
            _label(draw, (W - m, m), f"t {step}", size, _LABEL_BG, anchor_right=True)
        out = np.asarray(image).copy()
    return out


def mark_frames(frames, replan: Sequence[bool | None], plan_step: Sequence[int | None] | None = None, *,
                timeline: bool = True, **kwargs) -> np.ndarray:
    """:func:`mark_frame` of every frame, ``[N, H, W, 3]``.

    Args:
        frames: ``N`` frames, frame ``t`` the state acted upon at step ``t``.
        replan: the decision at each step; shorter than ``frames`` (the last
            frame has none) is padded with ``None``.
        plan_step: the plan step at each step, padded likewise.
        timeline: draw the episode's replan timeline on every frame.
        kwargs: :func:`mark_frame`'s ``border``, ``colour``, ``labels``.

    Raises:
        ValueError: more decisions than frames.
    """
    frames = [np.asarray(f) for f in frames]
    n = len(frames)
    replan = [None if r is None else bool(r) for r in replan]
    plan_step = list(plan_step) if plan_step is not None else [None] * len(replan)
    if len(replan) > n or len(plan_step) > n:
        raise ValueError(f"mark_frames: {len(replan)} decisions for {n} frames")
    history = list(replan) if timeline and any(r is not None for r in replan) else None
    replan += [None] * (n - len(replan))
    plan_step += [None] * (n - len(plan_step))
    if n == 0:
        return np.zeros((0, 0, 0, 3), np.uint8)
    return np.stack([mark_frame(f, replan[t], plan_step=plan_step[t], step=t, history=history, **kwargs)
                     for t, f in enumerate(frames)])


# ---------------------------------------------------------------------------------------------------- files
def _resize(frame: np.ndarray, scale: float) -> np.ndarray:
    from PIL import Image

    H, W = frame.shape[:2]
    size = (max(1, round(W * scale)), max(1, round(H * scale)))
    return np.asarray(Image.fromarray(frame).resize(size, Image.Resampling.LANCZOS))


def _prepare(frames, every: int, scale: float) -> list[np.ndarray]:
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be an integer >= 1, got {every!r}")
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale!r}")
    out = [np.asarray(f, dtype=np.uint8)[..., :3] for f in list(frames)[::every]]
    if not out:
        raise ValueError("no frames to write")
    return [_resize(f, scale) for f in out] if scale != 1 else out


def _format(path: Path) -> str:
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in VIDEO_FORMATS:
        raise ValueError(f"a video file ends in {' or '.join('.' + f for f in VIDEO_FORMATS)}, got {str(path)!r}")
    return fmt


def write_video(frames, path: str | os.PathLike, *, fps: float = 25.0, every: int = 1, scale: float = 1.0) -> Path:
    """Writes frames to ``path``, an ``.mp4`` or a looping ``.gif`` (by its suffix), playing in real time.

    Args:
        frames: ``[H, W, 3]`` uint8 frames (an array ``[N, H, W, 3]`` or a list).
        path: the file; its folder is created.
        fps: frames per second of ``frames`` in real time.
        every: keep every ``every``-th frame (each then lasts ``every / fps`` s).
        scale: resize by this factor (``0.5``: half the width and height).

    Returns:
        ``path``.

    Raises:
        ValueError: another suffix, no frames, a bad ``every`` or ``scale``.
        ModuleNotFoundError: an ``.mp4`` without ``imageio-ffmpeg`` (the ``video`` extra).
    """
    path = Path(path)
    fmt = _format(path)
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps!r}")
    if fmt == "mp4" and not mp4_available():
        raise ModuleNotFoundError(_MP4_MISSING)
    frames = _prepare(frames, every, scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "gif":
        import imageio.v3 as iio

        iio.imwrite(path, np.stack(frames), extension=".gif", duration=max(20, round(1000 * every / fps)), loop=0)
    else:
        import imageio.v2 as iio2

        H, W = frames[0].shape[:2]
        pad = ((0, H % 2), (0, W % 2), (0, 0))  # yuv420p needs even sizes
        frames = [np.pad(f, pad) for f in frames] if any(p[1] for p in pad) else frames
        iio2.mimwrite(path, frames, fps=fps / every, codec="libx264", quality=7, macro_block_size=1,
                      pixelformat="yuv420p")
    return path


def read_video(path: str | os.PathLike) -> np.ndarray:
    """The frames of an ``.mp4`` or ``.gif`` as ``[N, H, W, 3]`` uint8 (an mp4 needs ``imageio-ffmpeg``)."""
    import imageio.v3 as iio

    path = Path(path)
    if _format(path) == "mp4" and not mp4_available():
        raise ModuleNotFoundError(_MP4_MISSING)
    frames = iio.imread(path, index=None)
    return np.ascontiguousarray(frames[..., :3]) if frames.ndim == 4 else frames[..., None].repeat(3, -1)


def video_name(label: str) -> str:
    """``label`` as a file name: runs of characters other than letters, digits, ``.``, ``_``, ``-`` become ``_``.

    >>> video_name("FUT01β4"), video_name("FSA0.90")
    ('FUT01_4', 'FSA0.90')
    """
    return re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") or "video"


def video_paths(path: str | os.PathLike, formats: Sequence[str] | None = None) -> list[Path]:
    """The files to write for ``path``: itself if it ends in ``.mp4``/``.gif``, else ``path.<format>`` per format.

    Args:
        path: a file name, or a stem (``videos/FSA0.90_seed0``: the dot of the label is kept).
        formats: formats for a stem; default :func:`default_formats`.

    Examples:
        >>> [p.name for p in video_paths("v/FSA0.90_seed0", ["mp4", "gif"])]
        ['FSA0.90_seed0.mp4', 'FSA0.90_seed0.gif']
        >>> [p.name for p in video_paths("v/clip.gif")]
        ['clip.gif']
    """
    path = Path(path)
    if path.suffix.lower().lstrip(".") in VIDEO_FORMATS:
        return [path]
    formats = default_formats() if formats is None else tuple(formats)
    for fmt in formats:
        if fmt not in VIDEO_FORMATS:
            raise ValueError(f"unknown video format {fmt!r}; known: {VIDEO_FORMATS}")
    return [path.with_name(f"{path.name}.{fmt}") for fmt in formats]


def write_clip(clip: Clip, path: str | os.PathLike, *, fps: float | None = None, mark_replans: bool = True,
               formats: Sequence[str] | None = None, every: int = 1, scale: float = 1.0) -> list[Path]:
    """Writes a clip, its replans marked (:func:`mark_frames`) unless ``mark_replans=False``; the files written.

    ``path`` is a file or a stem (:func:`video_paths`); ``fps`` defaults to
    the clip's (the env's ``render_fps``), else 30.
    """
    frames = clip.marked() if mark_replans else np.stack(clip.frames)
    fps = fps if fps is not None else (clip.fps or 30.0)
    return [write_video(frames, p, fps=fps, every=every, scale=scale) for p in video_paths(path, formats)]


def log_clip(logger, clip: Clip, *, tag: str = "episode", step: int | None = None, fps: float | None = None,
             mark_replans: bool = True) -> None:
    """Sends a clip to a TorchRL logger through a ``torchrl.record.VideoRecorder`` (its ``dump``, at ``step``).

    The logger stores it its own way: the CSV logger as a file in its
    ``videos`` folder in its ``video_format`` (``"pt"`` by default),
    TensorBoard and W&B as a video of the run.
    """
    import torch
    from tensordict import TensorDict
    from torchrl.record import VideoRecorder

    frames = clip.marked() if mark_replans else np.stack(clip.frames)
    fps = fps if fps is not None else (clip.fps or 30.0)
    recorder = VideoRecorder(logger, tag, skip=1, make_grid=False, fps=int(round(fps)))
    for frame in frames:
        recorder(TensorDict({"pixels": torch.from_numpy(np.ascontiguousarray(frame))}, []))
    recorder.dump(step=step)


def contact_sheet(frames, path: str | os.PathLike, *, indices: Sequence[int] | None = None, count: int = 8,
                  columns: int = 4, scale: float = 1.0, gap: int = 4, background=(255, 255, 255)) -> Path:
    """Tiles some frames into one image (a PNG, or any format imageio writes by the suffix).

    Args:
        frames: ``[N, H, W, 3]`` frames (marked ones to show the marks).
        path: the image file; its folder is created.
        indices: the frames to show, in order; default ``count`` evenly spaced ones.
        count: how many frames without ``indices``.
        columns: frames per row.
        scale: resize each frame by this factor.
        gap: pixels between frames.
        background: the colour between frames.
    """
    import imageio.v3 as iio

    frames = list(frames)
    if not frames:
        raise ValueError("contact_sheet: no frames")
    if indices is None:
        indices = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int).tolist()
    tiles = [_resize(np.asarray(frames[i])[..., :3], scale) if scale != 1 else np.asarray(frames[i])[..., :3]
             for i in indices]
    H, W = tiles[0].shape[:2]
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    sheet = np.empty((rows * H + (rows + 1) * gap, columns * W + (columns + 1) * gap, 3), np.uint8)
    sheet[:] = background
    for k, tile in enumerate(tiles):
        r, c = divmod(k, columns)
        y, x = gap + r * (H + gap), gap + c * (W + gap)
        sheet[y:y + H, x:x + W] = tile
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, sheet)
    return path


# ---------------------------------------------------------------------------------------------------- rollouts
def _remove(env: TransformedEnv, transform: Transform) -> None:
    chain = env.transform
    if isinstance(chain, Compose):
        for i, t in enumerate(chain.transforms):
            if t is transform:
                chain.pop(i)
                env.empty_cache()
                return


def record_rollout(env: EnvBase, policy, steps: int, *, break_when_any_done: bool = True,
                   render: Callable[[], np.ndarray] | None = None) -> tuple[TensorDictBase, Clip]:
    """``env.rollout(steps, policy)`` with a :class:`FrameCapture` on the env for its duration.

    The env (one env, ``batch_size == ()``, built with ``render_mode="rgb_array"``)
    is left with the transforms it had. The rollout is the one ``env.rollout``
    gives without recording: seed the env before calling.

    Returns:
        The rollout's tensordict and its :class:`Clip`.
    """
    if tuple(env.batch_size):
        raise ValueError(f"record_rollout records one env, got batch_size {tuple(env.batch_size)}")
    wrapped = env if isinstance(env, TransformedEnv) else TransformedEnv(env)
    capture = FrameCapture(render=render)
    wrapped.append_transform(capture)
    try:
        td = wrapped.rollout(steps, policy=policy, break_when_any_done=break_when_any_done)
    finally:
        _remove(wrapped, capture)
    clip = capture.take()
    if clip is None:
        raise RuntimeError("record_rollout: the rollout took no step")
    return td, clip


def record_episode(env: EnvBase, policy, steps: int, path: str | os.PathLike, *, fps: float | None = None,
                   mark_replans: bool = True, every: int = 1, scale: float = 1.0,
                   break_when_any_done: bool = True) -> Path:
    """Rolls one episode of ``policy`` on ``env``, rendering each frame, and writes it as a video.

    Args:
        env: one env built with ``render_mode="rgb_array"``, prepared for the
            policy (a :class:`~torchrl_aui.gated.GatedPlanner` needs its
            ``prepare_env``) and seeded.
        policy: the acting policy; a gated planner's replans are marked.
        steps: the most steps (the episode may end before).
        path: the video file (``.mp4`` or ``.gif``), or a stem that gets the
            suffix of :func:`default_formats`.
        fps: frames per second in real time (default: the env's ``render_fps``, else 30).
        mark_replans: draw the marks of :func:`mark_frames`.
        every, scale: subsample and resize (:func:`write_video`).

    Returns:
        The file written.
    """
    _, clip = record_rollout(env, policy, steps, break_when_any_done=break_when_any_done)
    target = video_paths(path)[0]
    write_clip(clip, target, fps=fps, mark_replans=mark_replans, every=every, scale=scale)
    return target
