"""What every test-side checker prints: `ok:` per passed check, `FAIL:` and exit 1 on the first
failed one (the Rust side reads both)."""

import sys


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)
    print("ok:", msg)
