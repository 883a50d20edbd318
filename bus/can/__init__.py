"""CAN: the choice of a bus by its spec (``canbus``), the loopback CAN hub for kernels
without SocketCAN (``canloop``), and virtual SocketCAN interfaces (``vcan``)."""
