"""Loads a crease export with LeRobot's own LeRobotDataset and compares every frame with what
crease's reader gave (a JSON file written by the end-to-end test). Prints one JSON line.

    .venv-lerobot/bin/python scripts/lerobot_check_export.py EXPORT_DIR CREASE_JSON
"""
import json
import sys
import time
from importlib.metadata import version

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset



def torchcodec_loads():
    """torchcodec, LeRobot's default decoder, needs a system FFmpeg (libavcodec 4 to 8)."""
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401
        return True
    except Exception:
        return False


def check(dataset, episodes):
    """Every frame against crease's reading: the largest state, action and image errors."""
    assert dataset.num_episodes == len(episodes), (dataset.num_episodes, len(episodes))
    state_error = action_error = image_error = 0.0
    images_compared = interventions = 0
    index = 0
    for e, episode in enumerate(episodes):
        for f, (state, action) in enumerate(zip(episode["states"], episode["actions"])):
            item = dataset[index]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == f, (index, e, f)
            state_error = max(state_error, float(np.abs(item["observation.state"].numpy() - np.float32(state)).max()))
            action_error = max(action_error, float(np.abs(item["action"].numpy() - np.float32(action)).max()))
            interventions += int(item["intervention"])
            for camera, frames in episode["images"].items():
                if str(f) not in frames:
                    continue
                decoded = item[f"observation.images.{camera}"].numpy()  # C, H, W in 0..1
                decoded = np.transpose(decoded, (1, 2, 0)).reshape(-1) * 255.0
                recorded = np.array(frames[str(f)], dtype=np.float64)
                image_error = max(image_error, float(np.abs(decoded - recorded).mean()))
                images_compared += 1
            index += 1

    return {
        "frames": len(dataset),
        "expected_frames": index,
        "max_state_error": state_error,
        "max_action_error": action_error,
        "images_compared": images_compared,
        "max_image_error": image_error,
        "intervention_frames": interventions,
        "task": dataset[0]["task"],
    }


root, expected_path = sys.argv[1], sys.argv[2]
expected = json.load(open(expected_path))
report = {"lerobot": version("lerobot"), "backends": {}}
# LeRobot's default decoder when it loads (torchcodec), and PyAV, which bundles its FFmpeg.
for backend in (["torchcodec"] if torchcodec_loads() else []) + ["pyav"]:
    started = time.time()
    dataset = LeRobotDataset("crease/export-check", root=root, video_backend=backend)
    result = check(dataset, expected["episodes"])
    result["seconds"] = round(time.time() - started, 1)
    report["backends"][backend] = result
worst = lambda key: max(r[key] for r in report["backends"].values())
report.update({key: worst(key) for key in ["max_state_error", "max_action_error", "max_image_error"]})
first = next(iter(report["backends"].values()))
report.update({key: first[key] for key in ["frames", "expected_frames", "task"]})
print(json.dumps(report))
