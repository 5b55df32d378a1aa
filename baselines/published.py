"""Published results of the methods the thesis compares against (ch. 7.6), error in nm.

References 1.2 + 1.2 sin(2π f t) µm at 30/60/100 Hz and a stair, as in the thesis's own
experiments. ``None`` where the thesis gives no number (Chen's stair "drifts").
"""

REFS = ("stair", "sine30", "sine60", "sine100")

PUBLISHED = {
    "charge_feedback": {  # Chen et al., Fig. 7-23 / 7-24
        "source": "Fig. 7-23, 7-24 (L. S. Chen et al.)",
        "std_nm": {"stair": None, "sine30": 19.5, "sine60": 25.0, "sine100": 96.0},
        "range_nm": {"stair": [-80, 50], "sine30": [-40, 83], "sine60": [-89, 130], "sine100": [-695, 396]},
    },
    "hybrid_observer": {  # Liu et al., Fig. 7-29 / 7-30
        "source": "Fig. 7-29, 7-30 (S. T. Liu et al.)",
        "std_nm": {"stair": 3.4, "sine30": 12.5, "sine60": 16.2, "sine100": 15.4},
        "range_nm": {"stair": [-15, 15], "sine30": [-30, 30], "sine60": [-37, 37], "sine100": [-35, 35]},
    },
    "simple_linearization": {  # Wu et al., Fig. 7-35 / 7-36
        "source": "Fig. 7-35, 7-36 (C. J. Wu et al.)",
        "std_nm": {"stair": 1.63, "sine30": 3.586, "sine60": 5.891, "sine100": 11.65},
        "range_nm": {"stair": [-8.2, 10.3], "sine30": [-12.4, 11.7], "sine60": [-13.5, 13.15], "sine100": [-33.5, 17.6]},
    },
    "thesis": {  # Tables 7-10…7-13
        "source": "Tables 7-10…7-13 (the thesis, final configuration)",
        "std_nm": {"stair": 3.0, "sine30": 5.0, "sine60": 7.1, "sine100": 11.2},
        "range_nm": {"stair": [-12.4, 11.2], "sine30": [-20.1, 16.1], "sine60": [-19.7, 21.1], "sine100": [-36.3, 30.9]},
    },
}
