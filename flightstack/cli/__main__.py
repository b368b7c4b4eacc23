"""``python -m flightstack.cli``: the `mars` command."""

import sys

from flightstack.cli.main import main

sys.exit(main())
