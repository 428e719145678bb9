"""The command lines, the top layer: ``sb3-pref`` (``main``) and its subcommands collect, augment, train, label, enjoy
and benchmark, one module each. A module parses its flags and hands them to the layer below; no other part of the
package imports this one.
"""
