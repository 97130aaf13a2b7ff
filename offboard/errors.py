"""`LinkError`, the MAVLink link failure a user can act on, on its own: the command line
catches it (`groundstation.cli.main`) without importing the link (pymavlink, numpy).
`offboard.link` raises it and its subclasses."""


class LinkError(RuntimeError):
    """A MAVLink link failure a user can act on (the message names the URL / command)."""
