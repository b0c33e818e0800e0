"""The operators' web dashboard: the view model (``view``) and its aiohttp server (``server``)."""
