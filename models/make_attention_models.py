"""Make the entity-attention example pair in models/ (CartPole observations as tokens).

The old policy sees each of CartPole's 4 observations as a token of 5 features (its value and a
one-hot of which observation it is), embeds the tokens, runs one multi-head self-attention block
with a feed-forward layer (residuals, no norm) and pools them into Q-values for the 2 pushes. It
is trained briefly here to imitate a hand-written controller. The new policy has one more
feature per token (|value|), 3 heads instead of 2 at the same head_dim (attention width 8 -> 12)
and a feed-forward layer twice as wide. Both are exported with converters.torch (legacy exporter),
which writes the unit ids and layer ids:

    python models/make_attention_models.py      # rewrites models/entity_attn_*.onnx (seconds)
    onnx-surgery models/entity_attn_old.onnx models/entity_attn_new.onnx -o entity_attn.trained.onnx
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from onnx_surgery.converters import torch as ct  # noqa: E402
from make_models import CARTPOLE, cartpole_states, fit  # noqa: E402

warnings.filterwarnings("ignore")
FEATURES_OLD = ["value", "is_cart_position", "is_cart_velocity", "is_pole_angle", "is_pole_angular_velocity"]
FEATURES_NEW = FEATURES_OLD + ["abs_value"]
ACTIONS = ["push_left", "push_right"]


class EntityPolicy(nn.Module):
    def __init__(self, features: int, d: int = 8, heads: int = 2, ff: int = 16):
        super().__init__()
        self.embed = nn.Linear(features, d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.ff1 = nn.Linear(d, ff)
        self.ff2 = nn.Linear(ff, d)
        self.q = nn.Linear(d, 2)

    def forward(self, obs):                      # obs: [batch, 4 tokens, features]
        x = self.embed(obs)
        a, _ = self.attn(x, x, x, need_weights=False)
        x = x + a
        x = x + self.ff2(torch.relu(self.ff1(x)))
        return self.q(x.mean(1))


def tokens(states: np.ndarray, features: int) -> np.ndarray:
    """[n, 4] observations -> [n, 4, features] tokens: value, one-hot id (, |value|)."""
    n = len(states)
    out = np.zeros((n, 4, features), dtype=np.float32)
    out[:, :, 0] = states
    out[:, :, 1:5] = np.eye(4, dtype=np.float32)
    if features > 5:
        out[:, :, 5] = np.abs(states)
    return out


class _Flat(nn.Module):
    """For training with make_models.fit (which feeds 2-D batches)."""

    def __init__(self, policy: EntityPolicy, features: int):
        super().__init__()
        self.policy, self.features = policy, features

    def forward(self, x):
        return self.policy(x.view(-1, 4, self.features))


def main() -> int:
    torch.manual_seed(0)
    states, actions = cartpole_states(4000)
    old = EntityPolicy(len(FEATURES_OLD))
    fit(_Flat(old, 5), tokens(states, 5).reshape(len(states), -1), actions, epochs=15, loss="ce")
    with torch.no_grad():
        acc = (old(torch.from_numpy(tokens(states, 5))).argmax(1).numpy() == actions).mean()
    print(f"  old policy imitates the controller on {acc:.0%} of states")
    torch.manual_seed(1)
    new = EntityPolicy(len(FEATURES_NEW), d=12, heads=3, ff=32)
    for name, module, features in (("entity_attn_old.onnx", old, FEATURES_OLD), ("entity_attn_new.onnx", new, FEATURES_NEW)):
        example = torch.from_numpy(tokens(states[:2], len(features)))
        ct.export(module, example, HERE / name, dynamo=False, output_names=["q"],
                  units={"obs": features, "q": ACTIONS})
        print(f"  {name}: {(HERE / name).stat().st_size / 1024:.1f} KiB (tokens: {', '.join(CARTPOLE)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
