"""`tehor optimize`: text-guided joint optimization of the human and object (paper §3.3, §S6.2)."""
