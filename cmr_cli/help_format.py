"""How ``cmr ... --help`` shows parameters: one form for every command.

Typer renders a parameter's Python type (``<bool>``, ``<list[Path]>``, ``<int range>``)
and wraps arguments in its own brackets in the usage line (``{IMAGE...}...``,
``[[DIR]]``). :func:`tidy_help` re-classes the parameters of the built click command so
that

* a flag that takes no value shows no placeholder;
* an option's placeholder is a word a user reads: ``<path>``, ``<int>``, ``<number>``,
  ``<text>``, or the choices;
* an argument shows its name (its metavar, else its name in capitals) and no type, and
  the usage line shows ``NAME``, ``[NAME]`` or ``NAME...`` exactly once;
* every default reads ``[default: X]``: a help text's own ``(default: X)`` is moved
  there, and a ``--x/--no-x`` flag's default names the flag (``--texture``).

Only the display changes; parsing is Typer's own. With a Typer that lacks these hooks
(the help then looks as Typer draws it) nothing is changed.
"""

from __future__ import annotations

import re

__all__ = ["tidy_help", "placeholder", "split_default"]

_TYPE_WORDS = {"str": "text", "float": "number", "int range": "int", "float range": "number",
               "bool": "", "Path": "path"}
_DEFAULT_RE = re.compile(r"\s*\(default:?\s+((?:[^()]|\([^()]*\))*)\)")


def placeholder(typer_label: str | None) -> str:
    """The user-facing placeholder for Typer's type label: ``<list[Path]>`` -> ``<path>``,
    ``<int range>`` -> ``<int>``, ``<str>`` -> ``<text>``, ``<bool>`` -> ``""``; choices
    (``<a|b>``) become ``a|b``."""
    if not typer_label:
        return ""
    s = typer_label.strip()
    if s.startswith("<") and s.endswith(">"):
        s = s[1:-1]
    while s.startswith("list[") and s.endswith("]"):
        s = s[5:-1]
    if "|" in s:
        return s
    word = _TYPE_WORDS.get(s, s.lower())
    return f"<{word}>" if word else ""


def split_default(help_text: str | None) -> tuple[str | None, str | None]:
    """``("Output (default: x.mat beside it).", )`` -> ``("Output.", "x.mat beside it")``:
    the help without its ``(default: ...)`` part, and that part (None when there is none)."""
    if not help_text:
        return help_text, None
    m = _DEFAULT_RE.search(help_text)
    if not m:
        return help_text, None
    rest = (help_text[:m.start()] + help_text[m.end():]).strip()
    rest = re.sub(r"\s+([.,;:])", r"\1", rest)
    return rest, m.group(1).strip()


def _classes():
    try:
        from typer.core import TyperArgument, TyperOption
    except ImportError:  # pragma: no cover - a Typer without these classes
        return None
    needed = ("display_type", "display_type_rich", "_get_default_string", "_usage_display_name")
    if not all(hasattr(TyperOption, n) for n in needed[:3]) or not all(hasattr(TyperArgument, n) for n in needed):
        return None  # pragma: no cover - an older or newer Typer: leave its help alone

    class Option(TyperOption):
        def display_type_rich(self, ctx):
            if self.is_flag or getattr(self, "count", False):
                return ""
            if self.metavar is not None:
                return self.metavar
            return placeholder(self.display_type(ctx))

        def _get_default_string(self, *, ctx, show_default_is_str, default_value):
            if show_default_is_str:
                return str(self.show_default)
            if self.is_flag and self.secondary_opts and isinstance(default_value, bool):
                longs = [o for o in (self.opts if default_value else self.secondary_opts) if o.startswith("--")]
                return longs[0] if longs else super()._get_default_string(
                    ctx=ctx, show_default_is_str=False, default_value=default_value)
            return super()._get_default_string(ctx=ctx, show_default_is_str=False, default_value=default_value)

    class Argument(TyperArgument):
        @property
        def display_name_raw(self) -> str:
            return self.metavar if self.metavar is not None else (self.name or "").upper()

        def display_type_rich(self, ctx):
            return "" if self.metavar is not None else placeholder(self.display_type(ctx))

        def _rich_display_name(self) -> str:
            return self.display_name_raw

        def _usage_display_name(self) -> str:
            name = self.display_name_raw
            if self.nargs != 1 and not name.endswith("..."):
                name += "..."
            if not self.required and not name.startswith("["):
                name = f"[{name}]"
            return name

        def _get_default_string(self, *, ctx, show_default_is_str, default_value):
            if show_default_is_str:
                return str(self.show_default)
            return super()._get_default_string(ctx=ctx, show_default_is_str=False, default_value=default_value)

    return Option, Argument


def tidy_help(command) -> None:
    """Re-class the parameters of ``command`` (a click command or group built by Typer)
    and of its subcommands, as the module doc says. Idempotent."""
    classes = _classes()
    if classes is None:
        return
    Option, Argument = classes
    names = (getattr(command, "context_settings", None) or {}).get("help_option_names", ["--help"])
    todo = [command]
    while todo:
        cmd = todo.pop()
        todo.extend(getattr(cmd, "commands", {}).values())
        params = list(cmd.params)
        try:  # the --help option is made (and cached) on first use: make it now, to re-class it
            params.append(cmd.get_help_option(cmd.context_class(cmd, info_name=cmd.name, help_option_names=names)))
        except Exception:  # pragma: no cover - a click without this cache: --help keeps its look
            pass
        for p in params:
            if isinstance(p, Option.__mro__[1]):
                p.__class__ = Option
            elif isinstance(p, Argument.__mro__[1]):
                p.__class__ = Argument
            else:
                continue
            text, default = split_default(p.help)
            if default is not None:
                p.help = text
                if not p.show_default or p.default is None:
                    p.show_default = default
