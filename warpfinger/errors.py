"""Exception types. Every error a user can cause derives from :class:`WarpfingerError`.

The command line catches :class:`WarpfingerError`, prints its message on one line and
exits with status 2, so a bad scene or argument never ends in a traceback.
"""


class WarpfingerError(Exception):
    """A problem with the user's input or run, reported as one clear message."""


class SceneError(WarpfingerError):
    """A scene file (or an override of it) that breaks a rule."""


class MeshError(WarpfingerError):
    """A mesh that cannot be built, read or used (bad file, inverted element, open surface)."""
