"""One flag vocabulary across commands: ``--batch-size`` for frames per call, the old spellings still parse."""
from __future__ import annotations

from bfr.cli import build_parser


def test_profile_batch_size_flag_and_old_spelling():
    """``bfr profile`` takes ``--batch-size`` like the training commands; ``--batch`` still parses."""
    parser = build_parser()
    for flag in ("--batch-size", "--batch"):
        args = parser.parse_args(["profile", "--host", "h", "--data", "d", flag, "3"])
        assert args.batch_size == 3
