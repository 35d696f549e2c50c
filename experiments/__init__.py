"""Reproductions of the experiments of Canal and Taschin (2020,
"Neural Network Surgery in Deep Reinforcement Learning") with onnx-surgery's
public API.

Run ``python -m experiments --help``.  Results (one JSON per experiment,
variant and seed) are cached under ``experiments/results/runs/``; plots and
``experiments/RESULTS.md`` are generated from them.
"""
