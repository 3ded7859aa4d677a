"""LeRobot DiffusionPolicy with crease's `paper` shapes: inference latency of one chunk at batch 1
(10 DDIM steps, encoders included) and training samples/s at batch 8 with its own Adam preset, in
f32 and with its `use_amp` (bf16 autocast on CPU)."""
import json, time, sys, torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
cams = [f"observation.images.cam{i}" for i in range(3)]
config = DiffusionConfig(
    input_features={**{c: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96)) for c in cams},
                    "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(10,))},
    output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(10,))},
    crop_shape=(84, 84), use_separate_rgb_encoder_per_camera=True, down_dims=(256, 512, 1024),
    noise_scheduler_type="DDIM", num_inference_steps=10, device="cpu")
policy = DiffusionPolicy(config)
params = sum(p.numel() for p in policy.parameters())

def obs(b):
    batch = {"observation.state": torch.rand(b, 2, 10)}
    for c in cams:
        batch[c] = torch.rand(b, 2, 3, 96, 96)
    return batch

def median(xs):
    return sorted(xs)[len(xs) // 2]

policy.eval()
with torch.no_grad():
    b = obs(1)
    stacked = dict(b)
    stacked["observation.images"] = torch.stack([b[c] for c in cams], dim=-4)
    for _ in range(2):
        policy.diffusion.generate_actions(stacked)
    ms = []
    for _ in range(20):
        t = time.perf_counter(); policy.diffusion.generate_actions(stacked); ms.append((time.perf_counter() - t) * 1e3)
ms.sort()

policy.train()
optimizer = config.get_optimizer_preset().build(policy.parameters())
batch = obs(8)
batch["action"] = torch.rand(8, 16, 10) * 2 - 1
batch["action_is_pad"] = torch.zeros(8, 16, dtype=torch.bool)
def step(amp):
    # LeRobot's `use_amp`: autocast around the forward pass, bf16 on CPU.
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        loss, _ = policy.forward(dict(batch))
    optimizer.zero_grad(); loss.backward(); optimizer.step()
rates = {}
for amp in (False, True):
    step(amp)
    seconds = []
    for _ in range(7):
        t = time.perf_counter(); step(amp); seconds.append(time.perf_counter() - t)
    rates[amp] = 8 / median(seconds)
print(json.dumps({"params_total": params, "infer_ms_median": median(ms), "infer_ms_p95": ms[round(0.95 * (len(ms) - 1))],
                  "train_samples_per_s": rates[False], "train_samples_per_s_amp": rates[True],
                  "optimizer": type(optimizer).__name__,
                  "torch": torch.__version__, "threads": torch.get_num_threads()}, indent=2))
