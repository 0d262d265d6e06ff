"""What is printed or drawn about a benchmark: class statistics, previews, stitcher comparisons, verification."""
