"""Site operations: the router, the fleet generator, the launcher and the demo."""
