"""fri-mock: an emulator of the KUKA robot controller's side of FRI over UDP, with the MuJoCo plant behind it."""
