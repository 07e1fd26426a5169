"""Evaluating robotap in the simulator: episodes and their outcome records (`episodes`), the
sim's plan inputs (`plan_inputs`), the ground-truth selection to compare the paper's against
(`reference_selection`), placement precision (`precision`) and the servo bench
(`servo_bench`). The runtime knows nothing of this package; only the CLI does."""
