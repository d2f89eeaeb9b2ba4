"""WGS 84 positions ↔ local east/north metres around a point: the one definition of {W}'s horizontal plane.

The plane is the azimuthal-equidistant projection on the WGS 84 ellipsoid centred on the origin
(`plane_proj`), the CRS `pipeline.gis.local_crs` declares {W} to be, so the photos' GPS positions the
fit uses, the georeference's origin and the products' UTM coordinates all agree. Over a site it is the
tangent plane: against PROJ's topocentric conversion (true east/north/up) a point 100 m from the origin
differs by < 0.4 mm, and distances and azimuths from the origin are the ellipsoid's own (geodesics).
A sphere (the older equirectangular formula) is off by 0.2–0.6 % of the distance, depending on latitude.
The simulator, the live recording's UAV frames and the pipeline all use these functions.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["enu_from_geodetic", "geodetic_from_enu", "plane_proj"]


def plane_proj(lat0_deg: float, lon0_deg: float) -> str:
    """PROJ string of the local plane centred on (lat0, lon0): metres east (x) and north (y)."""
    return (f"+proj=aeqd +lat_0={float(lat0_deg)!r} +lon_0={float(lon0_deg)!r} +x_0=0 +y_0=0 "
            "+ellps=WGS84 +units=m +no_defs +type=crs")


@lru_cache(maxsize=64)
def _transformer(lat0_deg: float, lon0_deg: float):
    from pyproj import Transformer

    return Transformer.from_crs("EPSG:4326", plane_proj(lat0_deg, lon0_deg), always_xy=True)


def enu_from_geodetic(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float) -> np.ndarray:
    """(N, 2) local east, north [m] of WGS 84 positions around (lat0, lon0) (`plane_proj`)."""
    lat, lon = np.ravel(np.asarray(lat_deg, float)), np.ravel(np.asarray(lon_deg, float))
    e, n = _transformer(float(lat0_deg), float(lon0_deg)).transform(lon, lat)
    return np.column_stack([np.ravel(e), np.ravel(n)])


def geodetic_from_enu(east_m: float, north_m: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """(lat, lon) degrees of a local east/north offset from (lat0, lon0): the inverse of `enu_from_geodetic`."""
    lon, lat = _transformer(float(lat0_deg), float(lon0_deg)).transform(float(east_m), float(north_m),
                                                                         direction="INVERSE")
    return float(lat), float(lon)
