"""The documentation's pictures of the visual matching (docs/images/): per task, our first frame beside
SimplerEnv's photo of its scene, and a contact sheet of the scripted expert's canonical episode; and of the
occlusion-stress tasks (occlusion.jpg): per task, the first frame beside a later one as the policy sees it.

    python -m anchorvla_jax.sim.pictures --out docs/images          # ~5 min on two CPU cores
    python -m anchorvla_jax.sim.pictures --out docs/images --only occlusion

One batch of four envs (one canonical episode per task) runs the expert with rendering; frames are the
policy's 224x224 input. Written as JPEG (quality 80) to keep the repository small.
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import expert, tasks, visual
from anchorvla_jax.sim import scene as scene_lib

LABEL_HEIGHT = 16
JPEG_QUALITY = 80


def _labelled(frame: np.ndarray, label: str) -> Image.Image:
    """The frame at its own size with a one-line label above it."""
    image = Image.fromarray(np.asarray(frame, np.uint8))
    tile = Image.new("RGB", (image.width, image.height + LABEL_HEIGHT), (255, 255, 255))
    tile.paste(image, (0, LABEL_HEIGHT))
    ImageDraw.Draw(tile).text((3, 2), label, fill=(0, 0, 0), font=ImageFont.load_default())
    return tile


def _row(tiles: list[Image.Image], gap: int = 4) -> Image.Image:
    width = sum(t.width for t in tiles) + gap * (len(tiles) - 1)
    row = Image.new("RGB", (width, max(t.height for t in tiles)), (255, 255, 255))
    x = 0
    for tile in tiles:
        row.paste(tile, (x, 0))
        x += tile.width + gap
    return row


def _column(rows: list[Image.Image], gap: int = 4) -> Image.Image:
    column = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows) + gap * (len(rows) - 1)),
                       (255, 255, 255))
    y = 0
    for row in rows:
        column.paste(row, (0, y))
        y += row.height + gap
    return column


def write_pictures(out_dir, image_size: int = 224, episode_ids=(0, 7, 14, 21), sheet_frames: int = 8,
                   sheet_columns: int = 4) -> list[pathlib.Path]:
    """first_frames.jpg (one row per task: the resized photo, our first frame) and expert_<task>.jpg (the
    expert's episode, `sheet_frames` frames evenly spaced to the end)."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=True, image_width=image_size, image_height=image_size))
    task_ids = np.arange(tasks.NUM_TASKS)
    print(f"pictures: expert rollout of episodes {list(episode_ids)} (one per task) with {image_size}^2 rendering",
          flush=True)
    final, (before, _, done) = expert.rollout(env, jax.random.PRNGKey(0), np.asarray(episode_ids), task_ids,
                                              record_fn=lambda env, state, es: state.obs["image"])
    frames = np.concatenate([np.asarray(before), np.asarray(final.obs["image"])[None]])  # (T + 1, B, H, W, 3)
    done = np.concatenate([np.asarray(done), np.ones((1, len(task_ids)), bool)])
    success = np.asarray(final.metrics["success"])
    written = []
    rows = []
    for task in task_ids:
        scene_name = tasks.SCENE_OF_TASK[task]
        photo = visual.resize_photo(visual.load_photo(scene_name), image_size, image_size)
        title = tasks.TASK_TITLES[tasks.TASK_NAMES[task]]
        rows.append(_row([_labelled(photo, f"SimplerEnv photo ({scene_name})"),
                          _labelled(frames[0, task], f"ours, step 0: {title}")]))
        # The episode ends at its step limit (done before step t means frame t is the last one).
        last = int(np.argmax(done[:, task])) if done[:, task].any() else len(frames) - 1
        steps = np.unique(np.linspace(0, last, sheet_frames).round().astype(int))
        tiles = [_labelled(frames[t, task], f"step {t}") for t in steps]
        outcome = "success" if success[task] else "failure"
        grid = _column([_row(tiles[i:i + sheet_columns]) for i in range(0, len(tiles), sheet_columns)])
        header = _labelled(np.full((0, grid.width, 3), 255, np.uint8),
                           f"{title}: scripted expert, canonical episode {episode_ids[task]} ({outcome})")
        sheet = _column([header, grid])
        path = out_dir / f"expert_{tasks.TASK_NAMES[task]}.jpg"
        sheet.save(path, quality=JPEG_QUALITY)
        written.append(path)
    path = out_dir / "first_frames.jpg"
    _column(rows).save(path, quality=JPEG_QUALITY)
    written.append(path)
    for p in written:
        print(f"  wrote {p} ({p.stat().st_size / 1024:.0f} KB)")
    return written


def _record_poses(env, state, expert_state):
    return {"image": state.obs["image"], "geom_xpos": state.data.geom_xpos, "geom_xmat": state.data.geom_xmat}


def write_occlusion_picture(out_dir, image_size: int = 224, episode_ids=(0, 7, 14, 21), later_step: int = 24
                            ) -> pathlib.Path:
    """occlusion.jpg: per task (one row), the scripted expert's canonical episode on the occlusion-stress tasks
    (`BridgeEnvConfig.occlusion = "target"`): the first frame (the anchor, whole), the frame at `later_step` as
    the policy sees it (the target hidden) and the same frame unoccluded (rendered from the same poses)."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=True, image_width=image_size, image_height=image_size,
                                                    occlusion="target"))
    task_ids = np.arange(tasks.NUM_TASKS)
    print(f"pictures: occluded expert rollout of episodes {list(episode_ids)} to step {later_step}", flush=True)
    _, (records, _, _) = expert.rollout(env, jax.random.PRNGKey(0), np.asarray(episode_ids), task_ids,
                                        num_steps=later_step + 1, record_fn=_record_poses)
    records = jax.device_get(records)
    scene = visual.build_visual_scene(env.mj_model, image_size, image_size)
    whole = jax.jit(jax.vmap(lambda p, m, t: visual.render_frame(scene, p, m, t).rgb))(
        records["geom_xpos"][later_step], records["geom_xmat"][later_step], task_ids)
    rows = []
    for task in task_ids:
        title = tasks.TASK_TITLES[tasks.TASK_NAMES[task]]
        target = "basket" if tasks.SCENE_OF_TASK[task] == "sink" else scene_lib.TARGET_OBJECTS[task].name
        target = target.replace("_", " ")
        rows.append(_row([_labelled(records["image"][0, task], f"{title}: step 0 (the anchor)"),
                          _labelled(records["image"][later_step, task], f"step {later_step}, occluded: no {target}"),
                          _labelled(np.asarray(whole[task]), f"step {later_step} unoccluded (not shown)")]))
    path = out_dir / "occlusion.jpg"
    _column(rows).save(path, quality=JPEG_QUALITY)
    print(f"  wrote {path} ({path.stat().st_size / 1024:.0f} KB)")
    return path


def main(argv=None):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/images")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--only", choices=("all", "visual", "occlusion"), default="all",
                        help="visual: first_frames.jpg and the expert's sheets; occlusion: occlusion.jpg")
    args = parser.parse_args(argv)
    if args.only in ("all", "visual"):
        write_pictures(args.out, args.image_size)
    if args.only in ("all", "occlusion"):
        write_occlusion_picture(args.out, args.image_size)


if __name__ == "__main__":
    main()
