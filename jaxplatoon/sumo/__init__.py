"""SUMO beside our simulator (the ``sumo`` extra: ``pip install 'jaxplatoon[sumo]'``).

- :mod:`jaxplatoon.sumo.world`: a platoon on a straight single-lane road in SUMO, stepped
  at our dt, its HDVs driven by SUMO's drivers (:data:`DRIVERS`: Krauss, IDM, EIDM);
- :mod:`jaxplatoon.sumo.drive`: a controller (its safety layer, its online SI) driven
  through a scenario in SUMO and in our simulator by the same loop;
- :mod:`jaxplatoon.sumo.check`: our IDM against SUMO's, vehicle by vehicle;
- :mod:`jaxplatoon.sumo.report`: both worlds' table, figure and files
  (``python -m jaxplatoon sumo``).

Importing this package needs no SUMO; running a world without it raises
:class:`SumoMissing`, a ``ValueError`` that names the extra.
"""

from jaxplatoon.sumo.world import DRIVERS, SumoError, SumoMissing, SumoWorld, available

__all__ = ["DRIVERS", "SumoError", "SumoMissing", "SumoWorld", "available"]
