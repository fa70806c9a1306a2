"""Runs a ``pivotctl`` command line as the installed script does, then writes every module it imported.

    python tests/probe.py '["train", "--steps", "-5"]' modules.json

The refusal and start-up tests run it in a fresh process, so that what a command imports is all that is loaded.
"""

import json
import sys

words, out = json.loads(sys.argv[1]), sys.argv[2]
sys.argv = ["pivotctl", *words]
try:
    from pivotctl.cli import main

    main()
finally:
    with open(out, "w") as f:
        json.dump(sorted(sys.modules), f)
