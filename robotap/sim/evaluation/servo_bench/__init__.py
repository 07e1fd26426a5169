"""The simulated controller ablation of the paper (appendix "Simulated ablations"): a free
camera servoing on one procedural object over textured backgrounds, 20 objects x 24 motions.

- `assets`: procedural objects and backgrounds (numpy).
- `scene`: the MuJoCo world (`ServoScene`), usable by `ground_truth` and the `oracle` tracker.
- `trajectories`: the 480 camera motions.
- `runner`: one trajectory with every controller variant; the success criterion.

`robotap-bench ablation` (benchmarks/ablation.py) runs it over many trajectories.
"""
