"""The entry point this module was: a team flies in the one lab, ``python -m inspection.lab +experiment=<name>``."""

import sys

if __name__ == "__main__":  # one line, exit status 2
    print("error: a team flies in the lab with: python -m inspection.lab +experiment=collision_course|trained_team "
          "(docs/teams.md)", file=sys.stderr)
    raise SystemExit(2)
