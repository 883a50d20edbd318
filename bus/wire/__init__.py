"""The wire: the Zenoh session set-up (``session``) and every message of the rig, defined
once (``schema``)."""
