"""Layer 0: pieces every other layer uses and that know nothing of DEM.

``errors`` (the one sticky :class:`ErrorCode`), ``quaternion``, ``compaction`` (static-length
lists under jit), ``validation`` (option checks that name the parameter), ``size_classes``
(the one parser of screen size-class labels) and ``files`` (the one atomic writer).
"""
