"""The PC side of the hardware: controller links and digital I/O backends."""
