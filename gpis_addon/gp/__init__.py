"""The Gaussian process: covariance kernels, the step bounds of eq. (1)-(2)
and the online (Cholesky) sampler that draws values one at a time."""
