"""The entry point this module was: the team study is ``inspection.reproduce`` with a scale's teams."""

import sys

if __name__ == "__main__":  # one line, exit status 2
    print("error: the team study runs with: python -m inspection.reproduce scale=team_smoke|team_fast "
          "(docs/reproduce.md)", file=sys.stderr)
    raise SystemExit(2)
