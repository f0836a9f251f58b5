"""
The offline studies' worker pool: independent, deterministic runs on J processes.

``compare`` (:func:`t3mpc_ros.offline.compare.run_jobs`) and ``patrol_security``'s tracking
table (:func:`t3mpc_ros.offline.patrol.tracking_rows`) map one function over their runs;
the results come back in order, so they are the same for any number of workers.
"""

from concurrent.futures import ProcessPoolExecutor
import multiprocessing
from typing import Callable, List, Sequence, TypeVar

Job = TypeVar('Job')
Result = TypeVar('Result')


def map_jobs(function: Callable[[Job], Result], jobs: Sequence[Job],
             workers: int) -> List[Result]:
    """
    Return [function(job) for job in jobs], on ``workers`` processes when it is above 1.

    :param function: a module-level function (the workers import it).
    """
    if workers <= 1:
        return [function(job) for job in jobs]
    # spawn: a fresh interpreter per worker, nothing inherited from the caller (tests may
    # have ROS threads running).
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context('spawn')) as pool:
        return list(pool.map(function, jobs, chunksize=1))
