"""What every process of a run stands on: the bus (Zenoh sessions), the process
lifecycle (signals, identity, logging, a shared role entry), and the recording format
(its writer and its reader)."""
