# SP-RL: the Gaussian's mean projected through the filter's QP inside the actor, gradients through its active set;
# the env's filter stays behind it (docs/training.md#ways-to-learn-with-the-filter); needs rta=on.
# learn.alias_penalty=c (>= 0): c * ||mu - proj(mu)||^2 in the loss (Markgraf et al., arXiv 2509.12833)
# learn.learner=sac | td3: SAC or TD3, the projected sample (td3: noisy action) is the action (inspection/sac.py, conf/sac)
way: layer
alias_penalty: 0.0
