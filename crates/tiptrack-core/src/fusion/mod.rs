//! Track fusion center (the patent Eq. 5), cross-covariances, late data, CI, centralized reference.
