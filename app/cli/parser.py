"""The one argument parser class of the ``trirod`` command line.

argparse takes an argument that starts with ``-`` for an option unless it looks like a
negative number, and its pattern for one has no exponent: ``-5e-3`` became an unknown
option and ``--xyz-mm 1e-3 -5e-3 140`` failed with "expected 3 arguments". :class:`Parser`
reads every negative number (``-5``, ``-.5``, ``-5e-3``, ``-1.5E+2``) as a value; every
sub-command's parser is one (argparse makes sub-parsers of the parent's class).
"""

from __future__ import annotations

import argparse
import re

NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
"""A negative decimal number, with or without an exponent."""


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose negative numbers may carry an exponent."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # argparse's own pattern (r'^-\d+$|^-\d*\.\d+$') is an attribute of each parser
        self._negative_number_matcher = NEGATIVE_NUMBER
