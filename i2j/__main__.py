from i2j.cli import entry

entry()
