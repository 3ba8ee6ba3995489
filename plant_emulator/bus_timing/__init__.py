"""The timing of a physical CAN bus for the emulator: the modelled wire (:mod:`.medium`) and
the python-can bus that puts the emulator behind it (:mod:`.timed_bus`, ``edcal emulate
--bus-timing``). Only the emulator's side of the bus has a wire model."""
