"""Register-level emulators of every part, for hardware-in-the-loop tests and the simulator.

Each emulator gets what it should "see" from an injected callable and knows nothing of
worlds; each takes fault parameters.
"""
