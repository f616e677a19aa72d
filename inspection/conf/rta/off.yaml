# Run time assurance off: the policy's action goes to the env as it is (clipped to the box by the env).
# The same transform as rta=on, switched off (the factory leaves out a spec with enabled: false).
_target_: inspection.rta.transform.SafetyFilter
enabled: false
