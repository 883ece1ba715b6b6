"""The tare map in use, kept in the data directory (``tare_map.json``) across restarts.

The file holds the map (:meth:`model.estimation.tare_map.TareMap.to_dict`) with when and from
what it was made. A file that does not read as a map is left alone and reported, never used.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.contracts.tare_map import TareMapPublic
from model.errors import InvalidRequest
from model.estimation.tare_map import TareMap

log = logging.getLogger("trirod.tare_map")

FILE_NAME = "tare_map.json"


@dataclass(frozen=True, eq=False)
class KeptMap:
    map: TareMap
    created_at: float
    source: str

    def public(self) -> TareMapPublic:
        m = self.map
        return TareMapPublic(points=len(m.q), q_min_deg=np.degrees(m.q.min(axis=0)).tolist(),
                             q_max_deg=np.degrees(m.q.max(axis=0)).tolist(), mean_n=m.mean.tolist(),
                             signal_sd_n=m.signal_sd.tolist(), noise_sd_n=m.noise_sd.tolist(),
                             length_rad=m.length_rad.tolist(), created_at=self.created_at, source=self.source)


def load(folder: Path) -> KeptMap | None:
    """The kept map, or None (no file, or one that is not a map: logged)."""
    path = Path(folder) / FILE_NAME
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        return KeptMap(TareMap.from_dict(doc["map"]), float(doc["created_at"]), str(doc.get("source", "")))
    except (OSError, ValueError, KeyError, TypeError, InvalidRequest) as exc:
        log.warning("%s is not a tare map (%s): not used", path, exc)
        return None


def save(folder: Path, tare_map: TareMap, source: str) -> KeptMap:
    """Keep ``tare_map`` (written whole, then renamed: a crash leaves the old one or the new)."""
    kept = KeptMap(tare_map, time.time(), source)
    path = Path(folder) / FILE_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"map": tare_map.to_dict(), "created_at": kept.created_at, "source": source}) + "\n",
                   encoding="utf-8")
    os.replace(tmp, path)
    return kept


def remove(folder: Path) -> None:
    (Path(folder) / FILE_NAME).unlink(missing_ok=True)
