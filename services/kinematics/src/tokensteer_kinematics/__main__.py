"""`python -m tokensteer_kinematics`: run the kinematics service until SIGTERM/SIGINT."""

from .service import main

if __name__ == "__main__":
    raise SystemExit(main())
