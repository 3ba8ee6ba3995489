"""CANopen (CiA 301) and servo drive profile (CiA 402) for the Dual-V drives.

- :mod:`.cob` COB-IDs, :mod:`.nmt` NMT, :mod:`.sdo` SDO frames, :mod:`.abort` abort codes,
  :mod:`.emcy` EMCY codes, :mod:`.statemachine` the CiA 402 state machine,
- :mod:`.od` the object dictionary loaded from ``drivers/data/edcal_drive.eds``,
  :mod:`.objects` the objects code names, :mod:`.setup` what the master configures,
- :mod:`.errors` the exceptions of the master, :mod:`.master` the master itself, composed of
  its services: :mod:`.dispatch` (the receive pump), :mod:`.sdo_client`, :mod:`.nmt_master`,
  :mod:`.watch` (statusword, EMCY) and :mod:`.cyclic` (SYNC, PDOs); :mod:`.bus` opens its bus,
  :mod:`.scan` reads what is on it.
"""

from drivers.cia402.errors import (
    BusError,
    ConfigurationMismatch,
    DriveError,
    DriveFault,
    FeedbackIntegrityError,
    FeedbackTimeout,
    HeartbeatLost,
    NmtStateChanged,
    SdoAbort,
    SdoTimeout,
)

__all__ = [
    "BusError", "ConfigurationMismatch", "DriveError", "DriveFault", "FeedbackIntegrityError", "FeedbackTimeout",
    "HeartbeatLost", "NmtStateChanged", "SdoAbort", "SdoTimeout",
]
