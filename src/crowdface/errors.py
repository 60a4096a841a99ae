class CrowdfaceError(Exception):
    """A problem with the user's input or files, reported as one clear line."""
