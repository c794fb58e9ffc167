"""Several CAVs in one platoon (``PlatoonConfig.cavs``): a safety layer per CAV
(:mod:`.layer`) and multi-agent PPO with one shared actor (:mod:`.train`). The
sub-platoon views they share are :mod:`jaxplatoon.subplatoons`."""
