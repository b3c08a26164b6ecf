from .local_global_registration import LocalGlobalRegistration

__all__ = ["LocalGlobalRegistration"]
