"""Root exception of the services package."""


class ServicesError(Exception):
    """Any error raised by irmpc's services, launch or command line."""
