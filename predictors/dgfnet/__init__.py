"""DGFNet (RA-L 2025) and its ablation rows."""
