"""The process boundary: wire protocol, zenoh sessions, service, its child process, client."""
