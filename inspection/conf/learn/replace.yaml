# PPO on the executed action: the filtered action is stored with its log-probability under the policy
# (docs/training.md#ways-to-learn-with-the-filter); needs rta=on. Optional intervention penalty in the reward:
# learn.penalty=c (>= 0) with learn.penalty_kind=norm (-c ||u_safe - u_des|| N) | count (-c per intervention)
way: replace
penalty: 0.0
penalty_kind: norm
