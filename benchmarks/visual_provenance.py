"""Where sim/visual.py's photos and colours come from, checked against SimplerEnv's own assets.

    python benchmarks/visual_provenance.py --assets ../shared/data/simplerenv_bridge

The packaged background photos must hold SimplerEnv's pixels, and the spoon, carrot, plate and eggplant colours
must be the mean colours of SimplerEnv's textures (the eggplant's over its textured mesh surface). This needs
SimplerEnv's asset files, which are not part of this repository, so it is a script and not a test.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
from PIL import Image

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.sim import visual


def _mean_texel(path, opaque_only=False):
    texels = np.asarray(Image.open(path).convert("RGBA"), np.float64).reshape(-1, 4) / 255
    if opaque_only:
        texels = texels[texels[:, 3] > 0.5]
    return texels[:, :3].mean(axis=0)


def _mesh_surface_colour(obj_path, texture_path):
    """Mean texture colour over a textured OBJ's surface: a barycentric grid of 28 samples per triangle,
    weighted by the triangle's area (texture row 0 = v of 1)."""
    vertices, uvs, faces = [], [], []
    for line in open(obj_path):
        fields = line.split()
        if fields and fields[0] == "v":
            vertices.append([float(x) for x in fields[1:4]])
        elif fields and fields[0] == "vt":
            uvs.append([float(x) for x in fields[1:3]])
        elif fields and fields[0] == "f":
            corners = [[int(i) - 1 for i in c.split("/")[:2]] for c in fields[1:]]
            faces += [(corners[0], corners[k], corners[k + 1]) for k in range(1, len(corners) - 1)]
    faces, vertices, uvs = np.asarray(faces), np.asarray(vertices), np.asarray(uvs)
    corners, corner_uv = vertices[faces[..., 0]], uvs[faces[..., 1]]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    grid = np.array([(i / 6, j / 6, 1 - i / 6 - j / 6) for i in range(7) for j in range(7 - i)])
    uv = np.einsum("kb,tbc->tkc", grid, corner_uv)
    texture = np.asarray(Image.open(texture_path).convert("RGB"), np.float64) / 255
    height, width = texture.shape[:2]
    rows = np.clip(((1 - uv[..., 1]) * height).astype(int), 0, height - 1)
    cols = np.clip((uv[..., 0] * width).astype(int), 0, width - 1)
    return (texture[rows, cols].mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()


def check(assets: pathlib.Path) -> None:
    """The packaged photos are SimplerEnv's pixels; the colours in sim/visual.py are the textures' means."""
    for name in visual.SCENE_PHOTOS.values():
        original = np.asarray(Image.open(assets / name).convert("RGB"))
        np.testing.assert_array_equal(np.asarray(Image.open(visual.ASSET_DIR / name).convert("RGB")), original)
    a = assets
    sampled = {
        "SPOON_RGB": _mean_texel(a / "bridge_spoon_generated_modified__texture_512.jpg"),
        "CARROT_RGB": _mean_texel(a / "bridge_carrot_generated_modified__texture_512.png", opaque_only=True),
        "PLATE_RGB": _mean_texel(a / "bridge_plate_objaverse__plate_texture.png"),
        "EGGPLANT_RGB": _mesh_surface_colour(a / "eggplant__collision.obj", a / "eggplant__textured.baked_texture.png"),
    }
    for name, colour in sampled.items():
        np.testing.assert_allclose(getattr(visual, name), colour, atol=0.002, err_msg=name)
    print(f"packaged photos and colours match the assets in {assets}")


if __name__ == "__main__":
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--assets", type=pathlib.Path, required=True, help="SimplerEnv's simplerenv_bridge folder")
    check(parser.parse_args().assets)
