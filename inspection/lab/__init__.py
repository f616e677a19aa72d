"""Lab emulation of the inspection task (docs/lab.md): a quadrotor in an aviary follows the scaled deputy."""
