"""Render the maze scene to docs/scene.png (needs an offscreen GL: MUJOCO_GL=osmesa or egl)."""

import os
import sys

import mujoco
import numpy as np
from PIL import Image

from maze.env import PassiveMazeEnv


def main(out: str = "docs/scene.png") -> None:
    env = PassiveMazeEnv()
    env.reset(seed=0)
    r = mujoco.Renderer(env.model, 480, 640)
    views = []
    for cam in ("overview", "top"):
        r.update_scene(env.data, camera=cam)
        views.append(r.render())
    r.close()
    Image.fromarray(np.concatenate(views, axis=1)).save(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    main(*sys.argv[1:])
