"""The `mars` command: the composition root. One subcommand per capability, each a thin wrapper
over the library, and the core's benchmarks.

May import every part of `flightstack`. The only part of the core that may import the processes
(`leader`, `follower`, `sim_bridge`, `mocap`), and then only lazily, inside a subcommand.
"""

from flightstack.cli.main import main

__all__ = ["main"]
