"""Errors that reach the user as one clear line and a non-zero exit code, never as a traceback."""

__all__ = ["WarpgsError", "ConfigError", "DataError", "FrameError"]


class WarpgsError(Exception):
    """Base of every error caused by the user's input rather than by a bug in warpgs."""

    exit_code = 1


class ConfigError(WarpgsError):
    """A scene file or command-line option is wrong: exits with code 2."""

    exit_code = 2

    def __init__(self, file: str, key: str, message: str):
        self.file, self.key = file, key
        super().__init__(f"{file}: {key}: {message}" if key else f"{file}: {message}")


class DataError(WarpgsError):
    """A dataset folder or one of its index files is missing or malformed: exits with code 3."""

    exit_code = 3


class FrameError(DataError):
    """One frame cannot be used (unreadable image, size mismatch, bad pose, empty depth)."""

    def __init__(self, index: int, file: str, message: str):
        self.index, self.file = index, file
        super().__init__(f"frame {index} ({file}): {message}")
