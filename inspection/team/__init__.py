"""Teams of deputies: their networks, training, checkpoints and a PettingZoo adapter (docs/teams.md)."""
