"""Backends: the simulator (default), HEBI actuators and Lab Streaming Layer EMG."""
