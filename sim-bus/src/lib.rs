//! Deterministic discrete-event virtual CAN buses with simulated CiA 402 drives.
