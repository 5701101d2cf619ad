"""Real sites: DEMs, LiDAR point clouds and building footprints -> World; results out to GIS tools.

`import_site(Box.from_bbox(...), ImportConfig(voxel_m=4), dem=..., points=[...], buildings=[...])`
returns a `SiteImport` whose `.world` is the same World the generator makes (shared/DESIGN.md
frames), plus what was read from each input (`.sources`). `lfscan_cli.sites.export` writes a flight's
measured voxels (LAS), tracks and mission box (GeoJSON, KML) and the world's surface (PLY/OBJ).
"""

from lfscan_cli.sites.box import Box
from lfscan_cli.sites.errors import SiteError
from lfscan_cli.sites.importer import ImportConfig, SiteImport, import_site

__all__ = ["Box", "ImportConfig", "SiteError", "SiteImport", "import_site"]
