"""The road: lanes, lane ends and which lane merges into which, in the main road's frame.

Built once per data set (:mod:`mpcmerge.data` builds it from a site's map: a SUMO ``.net.xml``, a
CommonRoad scenario's lanelets, …) and given to the planners in ``Observation.road``. See
:mod:`mpcmerge.road.model`.
"""

from mpcmerge.road.model import ENCROACHMENT_M, ROAD_FORMAT, Lane, Road

__all__ = ["ENCROACHMENT_M", "ROAD_FORMAT", "Lane", "Road"]
