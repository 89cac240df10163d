"""flowdance's domain core: music features, optical flow, the reward model and its data."""

import os

# torch's OpenMP threads spin while they wait for work unless told otherwise. On the 2 shared
# cores this project trains on, two spinning threads made a reward-model step slower than one
# thread (0.69 s against 0.77 idle, 1.15 s beside another busy process); waiting passively, two
# threads took 0.45 s idle and no longer than one beside a busy process. OpenMP reads the
# variable when torch loads, so it is set here, before any module of the package imports torch;
# a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
