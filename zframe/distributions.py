"""Upper tail probabilities of the chi-square and F distributions, the values
``scipy.stats.chi2.sf`` and ``scipy.stats.f.sf`` give, from ``scipy.special``.

``scipy.stats`` computes them with the same ``scipy.special`` functions behind its
argument checks, but importing it costs a process about 0.4 s of CPU and 40 MB (its
whole distribution catalogue is built at import); a localization or a tracker update
that needs one tail probability should not pay that. Equal to scipy.stats' values bit
for bit for positive, finite degrees of freedom, a statistic below the support (x < 0)
included (``sf = 1`` there), checked by tests/test_footprint.py.

>>> round(float(chi2_sf(7.815, 3)), 4)   # chi-square(3) 95 % point
0.05
>>> float(f_sf(-1e-17, 3, 20))           # below the support, as scipy.stats
1.0
"""

from __future__ import annotations

import numpy as np
from .scipy_ufuncs import chdtrc, fdtrc  # scipy.special's own ufuncs

__all__ = ["chi2_sf", "f_sf"]


def chi2_sf(x, df):
    """``P(X > x)`` for ``X ~ chi-square(df)`` (``scipy.stats.chi2.sf(x, df)``)."""
    return chdtrc(df, np.maximum(x, 0.0))


def f_sf(x, dfn, dfd):
    """``P(X > x)`` for ``X ~ F(dfn, dfd)`` (``scipy.stats.f.sf(x, dfn, dfd)``)."""
    return fdtrc(dfn, dfd, np.maximum(x, 0.0))
