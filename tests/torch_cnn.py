"""The small torch CNN that the migration tests pair with a Keras and a Flax CNN (conv1, conv2, out)."""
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
