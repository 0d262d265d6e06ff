"""Data sources: each turns one public dataset's raw layout into planned frames and BEV labels."""
