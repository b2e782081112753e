"""All benchmarks as one script: the same as ``warpmuscle bench`` (run with ``--help``)."""

import sys

from warpmuscle.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
