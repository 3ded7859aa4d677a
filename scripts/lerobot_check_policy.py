"""LeRobot's own actions for crease's check of a LeRobot checkpoint: loads the DiffusionPolicy and
its processors from the checkpoint, feeds it one observation (a JSON file crease wrote: the state,
each camera's RGB bytes and the starting noise) through `select_action` until a chunk's
`n_action_steps` actions are out, and prints them, unnormalised, as JSON."""
import json, sys
import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

checkpoint, observation_file = sys.argv[1], sys.argv[2]
policy = DiffusionPolicy.from_pretrained(checkpoint)
policy.eval()
preprocess, postprocess = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
observation = json.load(open(observation_file))
batch = {"observation.state": torch.tensor(observation["state"], dtype=torch.float32)}
for key, camera in observation["images"].items():
    pixels = torch.tensor(camera["rgb"], dtype=torch.uint8).view(camera["height"], camera["width"], 3)
    # LeRobot's datasets give images as float CHW in [0, 1].
    batch[key] = pixels.permute(2, 0, 1).float() / 255.0
noise = torch.tensor(observation["noise"], dtype=torch.float32)
batch = preprocess(batch)
actions = []
with torch.no_grad():
    for _ in range(policy.config.n_action_steps):
        action = policy.select_action(dict(batch), noise=noise)
        actions.append(postprocess(action).squeeze(0).tolist())
print(json.dumps({"actions": actions, "lerobot": __import__("lerobot").__version__}))
