"""The error a site import or export reports to the user as one line."""

from lfscan_cli.errors import WorldError


class SiteError(WorldError):
    """A DEM, point cloud, footprint file, box or export cannot be used (names the input and why)."""
