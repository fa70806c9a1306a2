"""pivotctl: learn, evaluate and deploy in-hand pivoting for position-controlled robots.

The pivoting task is the gymnasium env ``ENV_ID``, registered by :mod:`pivotctl.env` (so that
``import pivotctl`` stays light): ``import pivotctl.env`` and then ``gymnasium.make(pivotctl.ENV_ID)``,
or ``gymnasium.make("pivotctl.env:" + pivotctl.ENV_ID)``, which imports it for you.
"""

__version__ = "0.1.0"

ENV_ID = "pivotctl/Pivot-v0"
