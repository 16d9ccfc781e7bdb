"""posekit_cli: the ``posekit`` command. Argument parsing and exit codes only."""
