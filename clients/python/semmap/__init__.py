"""semmap: a Python client for the semmapd map server (numpy in, numpy out).

    import numpy as np
    import semmap

    with semmap.Client("localhost:50051") as c:
        c.create_map("street", resolution_m=0.1, label_schema="demo")
        ack = c.ingest("street", points, origin=(0, 0, 1.5), labels=labels, scan_id="s/0001")
        c.wait_integrated("street", ack.seq)
        r = c.query_points("street", points)

The generated protobuf modules live in the subpackage ``semmap.v1``, which the build writes to
``<build>/clients/python/gen/semmap/v1``; this package extends its search path over every
``semmap`` folder on ``sys.path`` so the two trees form one package (docs/python.md).
"""

import pkgutil

__path__ = pkgutil.extend_path(__path__, __name__)

from semmap.client import (FREE, MAX_BLOCK_POINTS, NO_LABEL, OCCUPIED, UNKNOWN,  # noqa: E402
                           ClassifyResult, Client, IngestResult, MapEvent, MapWatch, PointsResult,
                           RegionPage,
                           quaternion_from_rotation)
from semmap.errors import (AlreadyExistsError, InvalidArgumentError, NotFoundError,  # noqa: E402
                           OutOfRangeError, PermissionDeniedError, ResourceExhaustedError,
                           SemmapError, UnauthenticatedError, UnavailableError)
from semmap.v1 import map_service_pb2 as pb  # noqa: E402

__all__ = [
    "AlreadyExistsError", "ClassifyResult", "Client", "FREE", "IngestResult", "InvalidArgumentError",
    "MAX_BLOCK_POINTS", "MapEvent", "MapWatch", "NO_LABEL", "NotFoundError", "OCCUPIED",
    "OutOfRangeError", "PermissionDeniedError",
    "PointsResult", "RegionPage", "ResourceExhaustedError", "SemmapError", "UNKNOWN",
    "UnauthenticatedError", "UnavailableError", "pb", "quaternion_from_rotation",
]
