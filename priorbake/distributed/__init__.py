"""Baking datasets across processes and machines: work units, shards and executors.

A bake is a deterministic list of work units (:mod:`.units`, :mod:`.plan`);
a :class:`~priorbake.distributed.worker.UnitRunner` runs units with one model
session into stores that many writers share (:mod:`priorbake.cache.shared`);
executors hand units to workers: in this process (:mod:`.local`), Ray actors
(:mod:`.ray_executor`, extra ``ray``) or a SLURM job array (:mod:`.slurm`,
extra ``slurm``).
"""
