"""Episode videos (GIF) and per-task contact sheets (PNG) of rendered frames, drawn with Pillow (frames in, frames
out); the charts of results are in `evaluation.charts`."""

from __future__ import annotations

import pathlib
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from anchorvla_jax.evaluation.metrics import TASK_TITLES

MIN_SIDE = 256  # frames are upscaled (nearest) to at least this size so the text fits
BAR_HEIGHT = 28
GREEN, RED, GREY = (40, 170, 60), (200, 50, 40), (90, 90, 90)


def _font():
    return ImageFont.load_default()


def _annotate(frame: np.ndarray, top: str, bottom: str, colour) -> Image.Image:
    h, w = frame.shape[:2]
    scale = max(1, -(-MIN_SIDE // max(h, w)))
    image = Image.fromarray(np.asarray(frame, np.uint8)).resize((w * scale, h * scale), Image.NEAREST)
    canvas = Image.new("RGB", (image.width, image.height + 2 * BAR_HEIGHT), (0, 0, 0))
    canvas.paste(image, (0, BAR_HEIGHT))
    draw = ImageDraw.Draw(canvas)
    draw.text((4, 8), top, fill=(255, 255, 255), font=_font())
    draw.rectangle([0, image.height + BAR_HEIGHT, canvas.width, canvas.height], fill=colour)
    draw.text((4, image.height + BAR_HEIGHT + 8), bottom, fill=(255, 255, 255), font=_font())
    return canvas


def episode_stem(episode: dict) -> str:
    return f"{episode['task']}_ep{episode['episode_id']:02d}_seed{episode['seed']}"


def write_episode_gif(frames: np.ndarray, episode: dict, path: str | pathlib.Path, fps: int = 5) -> pathlib.Path:
    """frames (T, H, W, 3): the camera stream; the instruction above, the step and the outcome below
    (green once the success rule holds, red at the end of a failed episode)."""
    trace = episode["success_trace"]
    images = []
    for t, frame in enumerate(frames):
        last = t == len(frames) - 1
        holds = t > 0 and t - 1 < len(trace) and trace[t - 1]
        if last:
            text = f"step {t}: {'SUCCESS' if episode['success'] else 'FAILURE'}  retries {episode['retries']}"
            colour = GREEN if episode["success"] else RED
        else:
            text = f"step {t}" + ("  (success rule holds)" if holds else "")
            colour = GREEN if holds else GREY
        images.append(_annotate(frame, episode["instruction"], text, colour))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    durations = [int(1000 / fps)] * (len(images) - 1) + [1500]
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=False)
    return path


def write_contact_sheet(task: str, episodes: Sequence[dict], frames: Sequence[np.ndarray], path,
                        columns: int = 6) -> pathlib.Path:
    """One tile per episode: its first and last frame side by side, labelled with the outcome."""
    tiles = []
    for episode, f in zip(episodes, frames):
        pair = np.concatenate([f[0], f[-1]], axis=1)
        label = (f"ep {episode['episode_id']} s{episode['seed']}: "
                 f"{'OK' if episode['success'] else 'fail'} r{episode['retries']}")
        tiles.append(_annotate(pair, label, "success" if episode["success"] else "failure",
                               GREEN if episode["success"] else RED))
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    tw, th = tiles[0].size
    sheet = Image.new("RGB", (columns * tw, rows * th + BAR_HEIGHT), (255, 255, 255))
    ImageDraw.Draw(sheet).text((4, 8), f"{TASK_TITLES.get(task, task)}: "
                               f"{sum(e['success'] for e in episodes)}/{len(episodes)} successes",
                               fill=(0, 0, 0), font=_font())
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % columns) * tw, BAR_HEIGHT + (i // columns) * th))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


VIDEO_SELECTIONS = ("all", "outcomes")


def outcome_examples(episodes: Sequence[dict]) -> set[int]:
    """Indices of each task's first successful and first failed episode (in the results' order)."""
    chosen: dict[tuple[str, bool], int] = {}
    for i, episode in enumerate(episodes):
        chosen.setdefault((episode["task"], bool(episode["success"])), i)
    return set(chosen.values())


def write_videos(episodes: Sequence[dict], frames: Sequence[np.ndarray | None], video_dir,
                 select: str = "all") -> list[pathlib.Path]:
    """A GIF per episode ("all") or per task one success and one failure ("outcomes"), and a contact sheet per task
    of every recorded episode."""
    if select not in VIDEO_SELECTIONS:
        raise ValueError(f"video selection {select!r}: one of {VIDEO_SELECTIONS}")
    video_dir = pathlib.Path(video_dir)
    written = []
    gifs = outcome_examples(episodes) if select == "outcomes" else range(len(episodes))
    by_task: dict[str, list[int]] = {}
    for i, (episode, f) in enumerate(zip(episodes, frames)):
        if f is None:
            continue
        if i in gifs:
            written.append(write_episode_gif(f, episode, video_dir / f"{episode_stem(episode)}.gif"))
        by_task.setdefault(episode["task"], []).append(i)
    for task, indices in by_task.items():
        written.append(write_contact_sheet(task, [episodes[i] for i in indices], [frames[i] for i in indices],
                                           video_dir / f"{task}_contact_sheet.png"))
    return written
