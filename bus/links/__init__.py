"""The links' network impairments: what the network does to each message (``impair``), the
receiving end that makes it usable when due (``linkrx``), and the sending end that holds
it at the sender's egress (``linktx``)."""
