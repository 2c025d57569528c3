"""Container health check: exit 0 when the named service's liveliness token is visible.

python -m shared.healthcheck <service> [robot]
"""

from __future__ import annotations

import sys

from proto import keys
from shared.service_table import spec
from shared.zenoh_bus import ZenohBus
from shared.zenoh_config import build_config


def main() -> int:
    if len(sys.argv) not in (2, 3):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    service = spec(sys.argv[1]).name  # an unknown name exits with the list of services
    robot = sys.argv[2] if len(sys.argv) > 2 else "robot0"
    bus = ZenohBus(build_config())
    try:
        alive = keys.liveliness(robot, service) in bus.alive(keys.liveliness_pattern(), 2.0)
    finally:
        bus.close()
    print(f"{service}: {'alive' if alive else 'not alive'}")
    return 0 if alive else 1


if __name__ == "__main__":
    sys.exit(main())
