# Run time assurance off: the policy's action goes to the env as it is (clipped to the box by the env).
enabled: false
