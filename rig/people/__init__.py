"""People: the station's accounts and roles (``accounts``), who is signed in at the daemon
(``sessions``) and electronic signatures (``signature``). The CLI (`rig users`, `rig runs
release`), the daemon and the records use this room; the records keep account ids with
their names, never a credential or its hash."""

from rig.people.accounts import (
    ROLES,
    Account,
    AccountStore,
    SignInRefused,
    account_store,
    accounts_path,
)
from rig.people.signature import performed_by, sign

__all__ = ["ROLES", "Account", "AccountStore", "SignInRefused", "account_store",
           "accounts_path", "performed_by", "sign"]
