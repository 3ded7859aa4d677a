"""Writes a LeRobotDataset that crease did not write, with LeRobot's own LeRobotDataset.create:
a 14-joint bimanual robot ("aloha") with its own key names, one H.264 camera, two episodes of
15 frames at 10 Hz. Prints one JSON line: the keys, and every frame's state and action.

    .venv-lerobot-0.7.1/bin/python scripts/lerobot_make_dataset.py OUT_DIR
"""
import json
import sys
from importlib.metadata import version

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

JOINTS = [f"{side}_{joint}" for side in ("left", "right") for joint in
          ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
FRAMES, HEIGHT, WIDTH = 15, 48, 64


def create(root):
    """The dataset, H.264 (crease decodes H.264; LeRobot's default is AV1)."""
    features = {
        "observation.qpos": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "action": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "observation.images.cam_high": {
            "dtype": "video", "shape": (HEIGHT, WIDTH, 3), "names": ["height", "width", "channels"],
        },
    }
    try:  # 0.7: the encoder is a config of its own.
        from lerobot.configs.video import RGBEncoderConfig
        options = {"rgb_encoder": RGBEncoderConfig(vcodec="h264")}
    except ImportError:  # 0.4: a codec argument.
        options = {"vcodec": "h264"}
    return LeRobotDataset.create("lab/aloha-towel", fps=10, features=features, root=root,
                                 robot_type="aloha", **options)


def main(root):
    dataset = create(root)
    episodes = []
    for e in range(2):
        states, actions = [], []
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
        dataset.save_episode()
        episodes.append({"states": states, "actions": actions})
    if hasattr(dataset, "finalize"):
        dataset.finalize()
    print(json.dumps({"lerobot": version("lerobot"), "joints": JOINTS, "episodes": episodes}))


main(sys.argv[1])
