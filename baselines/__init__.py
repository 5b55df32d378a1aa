"""Baseline controllers: the thesis's own (Table 7-1) and, later, the methods it compares against."""
