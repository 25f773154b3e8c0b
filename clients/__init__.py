"""Client programs of the service: they talk to it over HTTP, and the server imports none of them."""
