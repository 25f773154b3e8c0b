"""A target's track as the files ground stations open: GPX, KML, GeoJSON, CSV (MCAP: mcap_export.py).

Every writer takes the track as pages of fixes in their JSON answer's shape (`fixes.answers`: `geo`
where the fix's model has a site) and yields one chunk of bytes per page, so a long track is
written in the memory of a page, however long it is (tests/service/test_exports.py holds the peak
memory of a 100,000-fix track to about a page's).

GPX and KML libraries build a whole document in memory, so the envelopes here are fixed text:
GPX's trackpoints are each gpxpy's own serialization of a GPXTrackPoint; KML's few elements
(a gx:Track of `when` and `gx:coord` per page, in one gx:MultiTrack) are written here, their
numbers by repr (every digit of the float). Heights are -depth in both, m (GPX `ele`, KML
altitudeMode absolute): the site's surface is taken as the ellipsoid (efiln/geo.py).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any
from xml.sax.saxutils import escape

import geojson
import orjson
from gpxpy.gpx import GPXTrackPoint
from gpxpy.gpxfield import gpx_fields_to_xml

from efiln.service.fixes import Fix, answers
from efiln.service.settings import Settings

PAGE = 1000  # fixes read from the store and written per chunk
GEOJSON_DIGITS = 9  # decimals kept of a GeoJSON coordinate: 1e-9 degrees, 0.1 mm (geojson's default, 6, is 0.1 m)

Answer = dict[str, Any]  # a fix as the track answers it
Page = list[Answer]


@dataclass(frozen=True, slots=True)
class Track:
    """What a writer is handed: whose track, which kind, its pages, and the settings (the sites)."""

    target: str
    kind: str
    pages: Iterable[Page]
    settings: Settings


Writer = Callable[[Track], Iterator[bytes]]


def read_pages(
    read: Callable[[int, int], tuple[list[Fix], int]], first: tuple[list[Fix], int], settings: Settings
) -> Iterator[Page]:
    """The track's pages as answers, from the page already read (`first`), then `read(after, PAGE)` by
    cursor until a page comes back short: one page in memory at a time. The pages are read as a
    poller reads them, not a snapshot: fixes stored meanwhile are in the file if they come after it."""
    fixes, cursor = first
    while fixes:
        yield answers(fixes, settings)
        if len(fixes) < PAGE:
            return
        fixes, cursor = read(cursor, PAGE)


def iso_time(t: float) -> datetime:
    """A fix's t (s since 1970, UTC) as a datetime in UTC."""
    return datetime.fromtimestamp(t, UTC)


def utc_text(t: float) -> str:
    """A fix's t in ISO 8601, UTC, to the microsecond: 2025-12-13T04:26:40.100000Z."""
    return iso_time(t).isoformat().replace("+00:00", "Z")


def title(track: Track) -> str:
    return f"{track.target} ({track.kind})"


def on_earth(page: Page) -> Iterator[Answer]:
    """The fixes of a page that have a position on the Earth (a model without a site gives none)."""
    return (fix for fix in page if fix.get("geo") is not None)


GPX_HEAD = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<gpx xmlns="http://www.topografix.com/GPX/1/1" version="1.1" creator="efiln" '
    'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
    'xsi:schemaLocation="http://www.topografix.com/GPX/1/1 http://www.topografix.com/GPX/1/1/gpx.xsd">\n'
    "<trk><name>{name}</name><trkseg>"
)


def gpx(track: Track) -> Iterator[bytes]:
    """GPX 1.1: one track, one segment, a trackpoint per fix with its time and elevation (-depth)."""
    yield GPX_HEAD.format(name=escape(title(track))).encode()
    for page in track.pages:
        points = (
            GPXTrackPoint(fix["geo"]["lat"], fix["geo"]["lon"], elevation=-fix["geo"]["depth"], time=iso_time(fix["t"]))
            for fix in on_earth(page)
        )
        yield "".join(gpx_fields_to_xml(p, "trkpt", "1.1", prettyprint=False) for p in points).encode()
    yield b"</trkseg></trk>\n</gpx>\n"


KML_HEAD = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<kml xmlns="http://www.opengis.net/kml/2.2" xmlns:gx="http://www.google.com/kml/ext/2.2">\n'
    "<Document><name>{name}</name><Placemark><name>{name}</name>\n"
    "<gx:MultiTrack><altitudeMode>absolute</altitudeMode><gx:interpolate>1</gx:interpolate>\n"
)


def kml(track: Track) -> Iterator[bytes]:
    """KML 2.2: one Placemark whose gx:MultiTrack holds a gx:Track per page (a gx:Track lists all its
    times before all its coordinates, so a page is the most that can be written without reading the
    track twice; gx:interpolate joins them into one line in Google Earth), altitudeMode absolute."""
    yield KML_HEAD.format(name=escape(title(track))).encode()
    for page in track.pages:
        fixes = list(on_earth(page))
        if not fixes:
            continue
        whens = "".join(f"<when>{utc_text(f['t'])}</when>" for f in fixes)
        coords = "".join(
            f"<gx:coord>{f['geo']['lon']!r} {f['geo']['lat']!r} {-f['geo']['depth']!r}</gx:coord>" for f in fixes
        )
        yield f"<gx:Track><altitudeMode>absolute</altitudeMode>{whens}\n{coords}</gx:Track>\n".encode()
    yield b"</gx:MultiTrack></Placemark></Document>\n</kml>\n"


def feature(fix: Answer, kind: str) -> geojson.Feature:
    """A fix as a GeoJSON Point [lon, lat, -depth] with the fix's local position and quality as properties."""
    geo, (x, y, z) = fix["geo"], fix["position"]
    point = geojson.Point((geo["lon"], geo["lat"], -geo["depth"]), precision=GEOJSON_DIGITS)
    properties = {
        "seq": fix["seq"],
        "t": fix["t"],
        "time": utc_text(fix["t"]),
        "kind": kind,
        "x": x,
        "y": y,
        "z": z,
        "depth": geo["depth"],
        "std": fix["std"],
        "valid": fix["valid"],
        "flags": fix["flags"],
        "model": fix["model"],
    }
    return geojson.Feature(geometry=point, properties=properties)


def geojson_(track: Track) -> Iterator[bytes]:
    """A FeatureCollection of Point features, one per fix (RFC 7946: WGS84, height in m above the
    ellipsoid), written feature by feature."""
    yield b'{"type": "FeatureCollection", "features": [\n'
    first = True
    for page in track.pages:
        # Built by the geojson package, written by orjson: geojson.dumps goes through the json module
        features = [orjson.dumps(feature(fix, track.kind)) for fix in on_earth(page)]
        if features:
            yield (b"" if first else b",\n") + b",\n".join(features)
            first = False
    yield b"\n]}\n"


LOCAL_COLUMNS = ["seq", "t_s", "time_utc", "x_m", "y_m", "z_m", "std_x_m", "std_y_m", "std_z_m"]
VELOCITY_COLUMNS = ["vx_m_s", "vy_m_s", "vz_m_s"]
GEO_COLUMNS = ["lat_deg", "lon_deg", "depth_m"]
FLAG_COLUMNS = ["residual_rel", "in_domain", "valid", "flags", "model"]


def csv_columns(kind: str, geo: bool) -> list[str]:
    """The header: units in the names (m, m/s, degrees; residual is |E(p) - E| / |E|)."""
    velocity = VELOCITY_COLUMNS if kind != "raw" else []
    return LOCAL_COLUMNS + velocity + (GEO_COLUMNS if geo else []) + FLAG_COLUMNS


def csv_row(fix: Answer, kind: str, geo: bool) -> list[Any]:
    row = [fix["seq"], fix["t"], utc_text(fix["t"])]
    row += [*fix["position"], *fix["std"]]
    if kind != "raw":
        row += fix["velocity"] or ["", "", ""]
    if geo:
        place = fix.get("geo")
        row += [place["lat"], place["lon"], place["depth"]] if place else ["", "", ""]
    return row + [fix["residual"], fix["in_domain"], fix["valid"], ";".join(fix["flags"]), fix["model"]]


def csv_(track: Track) -> Iterator[bytes]:
    """One row per fix, the local position always, lat/lon/depth columns when a site is set (empty on
    a fix whose model has none); floats in full (Python's repr)."""
    geo = track.settings.has_sites
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(csv_columns(track.kind, geo))
    for page in track.pages:
        writer.writerows(csv_row(fix, track.kind, geo) for fix in page)
        yield buffer.getvalue().encode()
        buffer.seek(0)
        buffer.truncate()
    if buffer.tell():  # the header of an empty track
        yield buffer.getvalue().encode()
