"""What a node runs on: its process's runtime over Zenoh (``node``), messages kept by step
for the lockstep loops (``mailbox``), and the inproc transport that steps the three
nodes in one process (``inproc``)."""
