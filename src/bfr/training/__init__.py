"""Training: one loop (``fit`` with a step function) and the two things it trains.

- ``bfr.training.loop``: ``fit``, the zero_grad / backward / clip / step / history / checkpoint loop.
- ``bfr.training.host``: ``train_host`` for the reference hosts (``bfr train-host``).
- ``bfr.training.repair``: ``train_repair`` for BFR-C / BFR-L / BFR-CL on a frozen host (``bfr repair``).

Scoring (``bfr.eval``, ``bfr.bench``) never imports this package.
"""
