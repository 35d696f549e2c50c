"""The small torch models that the migration tests pair with Keras and Flax ones (same layer names)."""
from __future__ import annotations

import torch
from torch import nn


class TorchCNN(nn.Module):
    def __init__(self, filters: int = 4):
        super().__init__()
        self.conv1 = nn.Conv2d(2, filters, 3)
        self.conv2 = nn.Conv2d(filters, 3, 3, padding=1)
        self.out = nn.Linear(3, 2)

    def forward(self, img):
        x = self.conv2(torch.relu(self.conv1(img)))
        return self.out(x.mean(dim=(2, 3)))


class TorchMLP(nn.Module):
    def __init__(self, n_in: int, hidden: int, n_out: int = 3):
        super().__init__()
        self.fc1 = nn.Linear(n_in, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.q = nn.Linear(hidden, n_out)

    def forward(self, obs):
        return self.q(torch.tanh(self.fc2(torch.relu(self.fc1(obs)))))
