"""Batched closed-loop evaluation for ``omr tune`` and ``omr robust`` (offline; never on the robot).

K candidate configurations run side by side, numpy over the batch axis: plant (``plant.py``), the drives'
quantisation (``drives.py``), the estimator (``estimator.py``) and eq. 26 / eq. 47 (``controller.py``), in the
order of lockstep ``omr hil`` (``evaluate.py``). Each module mirrors one scalar module of ``firmware_py``/``hil``
line by line (same equations, same order of operations); ``tests/test_batch.py`` holds the batched controller and
estimator to the scalar ones within 1e-9. The robot keeps the scalar step.
"""

from tools.batch.evaluate import EvalResult, evaluate, evaluate_many

__all__ = ["EvalResult", "evaluate", "evaluate_many"]
