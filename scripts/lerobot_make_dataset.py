"""Writes a LeRobotDataset that crease did not write, with LeRobot's own LeRobotDataset.create:
a 14-joint bimanual robot ("aloha") with its own key names, one camera in LeRobot's default
codec (AV1, SVT-AV1's smallest frame: 64x64), two episodes of 15 frames at 10 Hz, each image one flat grey level. Prints one JSON line: the joint names, and
every frame's state, action and grey level.

    .venv-lerobot-0.7.1/bin/python scripts/lerobot_make_dataset.py OUT_DIR
"""
import json
import sys
from importlib.metadata import version

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

JOINTS = [f"{side}_{joint}" for side in ("left", "right") for joint in
          ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
FRAMES, HEIGHT, WIDTH = 15, 64, 64


def create(root):
    """The dataset, its videos encoded as LeRobot encodes them by default."""
    features = {
        "observation.qpos": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "action": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "observation.images.cam_high": {
            "dtype": "video", "shape": (HEIGHT, WIDTH, 3), "names": ["height", "width", "channels"],
        },
    }
    return LeRobotDataset.create("lab/aloha-towel", fps=10, features=features, root=root,
                                 robot_type="aloha")


def main(root):
    dataset = create(root)
    episodes = []
    for e in range(2):
        states, actions, levels = [], [], []
        for f in range(FRAMES):
            state = np.array([0.01 * (f + j) + e for j in range(14)], dtype=np.float32)
            action = state + np.float32(0.5)
            level = np.uint8((f * 15 + e * 60) % 250)
            dataset.add_frame({
                "observation.qpos": state,
                "action": action,
                "observation.images.cam_high": np.full((HEIGHT, WIDTH, 3), level, dtype=np.uint8),
                "task": "fold the towel in half",
            })
            states.append(state.tolist())
            actions.append(action.tolist())
            levels.append(int(level))
        dataset.save_episode()
        episodes.append({"states": states, "actions": actions, "levels": levels})
    if hasattr(dataset, "finalize"):
        dataset.finalize()
    print(json.dumps({"lerobot": version("lerobot"), "joints": JOINTS, "episodes": episodes}))


main(sys.argv[1])
