"""``rig users``: the station's accounts (rig.people) — add, list, disable, a new
credential. A credential is asked for twice on a terminal (not shown), or read as one line
from standard input when that is not a terminal; it is stored as an argon2id hash only."""

from __future__ import annotations

import getpass
import sys
from pathlib import Path

import typer
from rich import box
from rich.table import Table

from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    command_group,
    console,
    exits_on_error,
    load_station,
    print_json,
    say,
    text,
)
from rig.errors import BadInput
from rig.people import ROLES, account_store, accounts_path
from rig.people.accounts import check_id, check_roles

app = command_group("The station's accounts: who signs in at the page, with which roles, "
                    "and who signs releases.")


def read_credential(prompt: str, confirm: bool = False) -> str:
    """A credential: typed twice without echo on a terminal (``confirm``), else the first
    line of standard input (a badge reader's or a script's)."""
    if not sys.stdin.isatty():
        line = sys.stdin.readline()
        if not line:
            raise BadInput(f"{prompt}: standard input is empty (expected one line)")
        return line.rstrip("\r\n")
    first = getpass.getpass(f"{prompt}: ")
    if confirm and getpass.getpass(f"{prompt} again: ") != first:
        raise BadInput(f"{prompt}: the two entries differ")
    return first


ROLE_OPTION = typer.Option(
    ..., "--role", help=f"One of {', '.join(ROLES)}; repeat it for more than one.")


@app.command("add")
def add(
    account: str = typer.Argument(..., help="The user name (its account id: never reused)."),
    role: list[str] = ROLE_OPTION,
    name: str = typer.Option(None, "--name", help="The name records and certificates show "
                             "(default: the user name)."),
    badge: str = typer.Option(None, "--badge", help="The id its badge scans as."),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Add an account with its roles and credential (a PIN or a password of 4 … 128
    characters)."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        check_id(account), check_roles(role)  # before the credential is asked for
        credential = read_credential(f"credential for {account}", confirm=True)
        added = store.add(account, credential, role, name=name, badge=badge)
    if as_json:
        print_json(added.to_dict())
        return
    say("[green]added[/] {} ({}): {} · accounts {}", added.id, added.name,
        ", ".join(added.roles), accounts_path(config), soft_wrap=True)


@app.command("list")
def list_users(station: Path = STATION_OPTION, as_json: bool = JSON_OPTION) -> None:
    """The accounts, their roles and badges (never their credentials)."""
    config = load_station(station)
    with exits_on_error():
        accounts = account_store(config).list()
    if as_json:
        print_json([a.to_dict() for a in accounts])
        return
    if not accounts:
        say("no accounts in {}: add one with rig users add NAME --role R", accounts_path(config),
            soft_wrap=True)
        return
    table = Table(title=text("accounts in {}", accounts_path(config)), title_justify="left",
                  box=box.SIMPLE_HEAD, pad_edge=False)
    for column in ("account", "name", "roles", "badge", "state", "since"):
        table.add_column(column)
    for a in accounts:
        table.add_row(cell(a.id), cell(a.name), cell(", ".join(a.roles)), cell(a.badge or "—"),
                      cell("disabled" if a.disabled else "active"), cell(a.created_at))
    console.print(table)


@app.command("disable")
def disable(account: str = typer.Argument(...), station: Path = STATION_OPTION) -> None:
    """Disable an account: it signs in no more (its sessions end); the records that name
    it keep its id."""
    config = load_station(station)
    with exits_on_error():
        done = account_store(config).disable(account)
    say("[yellow]disabled[/] {} ({})", done.id, done.name)


@app.command("passwd")
def passwd(account: str = typer.Argument(...), station: Path = STATION_OPTION) -> None:
    """Give an account a new credential (and unlock it after too many wrong ones)."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        if store.get(account.strip().lower()) is None:
            raise BadInput(f"no account {account}")
        done = store.passwd(account, read_credential(f"new credential for {account}",
                                                     confirm=True))
    say("[green]new credential[/] for {} ({})", done.id, done.name)
