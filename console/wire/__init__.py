"""The wire and the link: the messages and keys both sides speak (protocol), the zenoh session and its
security (zenoh_config, pairing), and the console's side of the link kept safe on a busy machine
(link, heartbeat keeper, e-stop path, process priority). The simulator imports protocol from here."""
