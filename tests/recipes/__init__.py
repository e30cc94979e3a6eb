"""The CONTRIBUTING recipes as files: one toy of each extension point (``tests/test_recipes.py`` loads them)."""
