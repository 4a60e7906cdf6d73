"""tether-web: the browser view of a running tetherd (a client of its socket, like tetherctl)."""
