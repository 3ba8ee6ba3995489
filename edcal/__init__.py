"""Command line and orchestration: wires the controller, the emulator and the tools together."""
