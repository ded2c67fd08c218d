"""Exception classes for mistakes a user can make: each carries one clear line."""


class HRegNetError(Exception):
    """Base class: the CLI prints the message as one line and exits non-zero."""


class CheckpointError(HRegNetError):
    """A weights file is missing, not a checkpoint, truncated or of another architecture."""


class DataError(HRegNetError):
    """A point cloud, KITTI file or bag is missing or malformed."""
