"""What the benchmark scripts share in their records: commands as a user types them."""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def shown(arg):
    """A command-line argument as the results show it: a path under the
    repository relative to its root, any other absolute path by its name only
    (no machine's paths in the records)."""
    if not os.path.isabs(arg):
        return arg
    if arg.startswith(ROOT + os.sep):
        return os.path.relpath(arg, ROOT)
    return os.path.basename(arg)
