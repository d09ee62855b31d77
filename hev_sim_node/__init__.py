"""Drive-cycle simulator node for the hev-ems closed loop."""
