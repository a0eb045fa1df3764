"""casadi Functions generated to C, compiled with the system compiler, cached on disk and
called through raw ctypes with preallocated buffers (the MPC's SQP step; the loop's HTE
horizon, reference and FLA kernels)."""
