# Reward of the local driving agents (testbed/rl/reward.py; the paper's eq. 6-8):
#   r = alpha.safety * r_safety + alpha.effi * r_effi + alpha.dev * r_dev
# computed on the state a transition leads to (o_{t+1}). Every key is required; unknown keys are errors.
description: >
  The paper's reward with this testbed's weights. The paper gives the beta orderings but no
  numbers for alpha or beta: the values below are ours. They sum to 1 (alpha) and to 1 per
  direction (beta), so r_safety lies in [0, 1] for every movement and r lies in about [-1, 1];
  safety carries half of the weight, efficiency and lane keeping the rest.

alpha:
  safety: 0.5   # TTC term first: the system's purpose is safe passage
  effi: 0.3     # speed towards the limit
  dev: 0.2      # lane keeping; smallest, since a turning path may leave the lanes' centrelines

# weight of the TTC to the nearest object of each front area (LF, MF, RF), by the ego's movement;
# the orderings are checked on load: straight MF > LF = RF and left LF > MF > RF (the paper's, a left
# turn being Japan's kerb-side turn), right RF > MF > LF (derived: the mirror image; in left-hand
# traffic the right turn crosses the oncoming lanes, which lie to its right front too; the same
# orderings hold in right-hand traffic, see testbed/rl/reward.py beta_orderings). The values are ours.
beta:
  straight: {LF: 0.2, MF: 0.6, RF: 0.2}
  left:     {LF: 0.5, MF: 0.3, RF: 0.2}
  right:    {LF: 0.2, MF: 0.3, RF: 0.5}

tau_thr_s: 3.0     # TTC threshold, s (Japanese traffic rule, as in the paper)
v_max_kmh: route   # r_effi's v_max: the speed limit of the movement's route in the SUMO network
                   # (20 km/h at #1, the paper's test field; 30 km/h on #2's turns, 40 on its main road);
                   # or a number, km/h, for one v_max everywhere
distance: centre   # relative distance between centre points (the paper's Fig. 4); the only measure
