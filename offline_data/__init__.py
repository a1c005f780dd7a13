"""Offline dataset: behaviour policy, parallel collection on Ray actors, dataset format, labels.

* :mod:`offline_data.behaviour` -- the exploring, violation-provoking behaviour policy.
* :mod:`offline_data.collect`   -- ``collect(transitions, out, workers, seed, progress)`` on Ray.
* :mod:`offline_data.dataset`   -- the on-disk format (Minari, arrow backend), ``save``, ``load``.
  Its parts: :mod:`offline_data.schema` (columns, format names), :mod:`offline_data.storage`
  (atomic write, verify, read) and :mod:`offline_data.records` (the learner's records).
* :mod:`offline_data.labels`    -- constraint labels for every experiment configuration from one
  collection (``OfflineDataset.labels_for(config)``).

Only the light modules are imported here; ``collect`` (Ray) is imported where it is used.
"""

from offline_data.behaviour import DEFAULT_PARAMS, BehaviourParams, BehaviourPolicy
from offline_data.dataset import DatasetError, OfflineDataset, load, save, verify
from offline_data.labels import REPORTED_CONFIGS

__all__ = [
    "DEFAULT_PARAMS",
    "REPORTED_CONFIGS",
    "BehaviourParams",
    "BehaviourPolicy",
    "DatasetError",
    "OfflineDataset",
    "load",
    "save",
    "verify",
]
