class CrowdfaceError(Exception):
    """A problem with the user's input or files, reported as one clear line."""


class NotFound(CrowdfaceError):
    """A crowd, member or job that does not exist (the studio answers 404)."""

