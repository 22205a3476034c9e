"""The shipped pretrained models (``pretrained:<name>``, resolved by :mod:`ucap.core.pretrained`);
``python -m ucap.pretrained build|verify`` builds or checks them."""
