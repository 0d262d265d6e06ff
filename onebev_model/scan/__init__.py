"""Selective-scan engines behind `onebev_model.selective_scan.selective_scan_fn`.

Every engine implements the same core recurrence on already prepared tensors (delta after bias and
softplus, everything in one float dtype), per batch b, channel d, state index n and step t:

    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * u_t,   h_0 = 0
    y_t = sum_n C_t * h_t

as a pair ``forward(u, delta, A, B, C, chunk) -> (y, h_entry)`` and
``backward(gy, u, delta, A, B, C, h_entry, chunk) -> (du, ddelta, dA, dB, dC)``, where ``h_entry``
(batch, dim, n_chunks, N) holds the state entering each chunk of ``chunk`` steps: the only thing
saved between forward and backward besides the inputs, so memory does not grow with the number of
steps. Shapes: u, delta (batch, dim, L); A (dim, N); B, C (batch, groups, N, L).
"""
