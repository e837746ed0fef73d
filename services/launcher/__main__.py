"""``python -m services.launcher``: the same as ``vgf up``."""

from services.launcher import main_up

if __name__ == "__main__":
    raise SystemExit(main_up())
