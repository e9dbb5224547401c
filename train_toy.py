"""Training, closed-loop evaluation and the mode-switching analysis (not written yet).

This file will hold the project's main job (issue: "Training, closed-loop evaluation and the
headline comparison"): collect demos, train the frame-only and IntentVLA-mini policies,
evaluate them in closed loop, compute ICC-L2 and P_switch, and write a results folder.
Nothing here works yet; until it does, the README's first command draws the toy tasks.
"""
