//! Certificates for zenoh's TLS links: a site's own certificate authority and, signed by it, one
//! certificate per agent whose common name is the agent's id (zenoh's access control matches a
//! link's peer by that name, `cert_common_names`).
//!
//! Every certificate serves both ends of a link (a zenoh peer listens and dials with the same
//! one), so a leaf carries both the server and the client extended key usage; its subject
//! alternative names are the hosts its peers dial it by (`verify_name_on_connect`). Keys are
//! ECDSA P-256, written as PKCS#8 PEM.

use std::net::IpAddr;

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose, SanType,
};

/// What a certificate could not be made of.
#[derive(Debug, thiserror::Error)]
pub enum CertError {
    /// rcgen could not make or sign it.
    #[error("certificate `{name}`: {source}")]
    Rcgen {
        /// The certificate's common name.
        name: String,
        /// Why.
        #[source]
        source: rcgen::Error,
    },
    /// An empty host among a certificate's names (the common name given).
    #[error("certificate `{0}`: a host name must not be empty")]
    EmptyHost(String),
}

/// A certificate and its private key, PEM.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pem {
    /// The certificate.
    pub cert: String,
    /// Its private key (PKCS#8).
    pub key: String,
}

/// A site's certificate authority: signs its agents' certificates.
pub struct SiteCa {
    issuer: Issuer<'static, KeyPair>,
    pem: Pem,
}

impl std::fmt::Debug for SiteCa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SiteCa")
            .field("cert", &self.pem.cert)
            .finish_non_exhaustive()
    }
}

fn named(name: &str) -> DistinguishedName {
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, name);
    dn
}

impl SiteCa {
    /// A new authority named `coloc site <site>` (a fresh key each call).
    pub fn new(site: &str) -> Result<Self, CertError> {
        let name = format!("coloc site {site}");
        let err = |source| CertError::Rcgen {
            name: name.clone(),
            source,
        };
        let mut params = CertificateParams::default();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name = named(&name);
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let key = KeyPair::generate().map_err(err)?;
        let cert = params.self_signed(&key).map_err(err)?;
        let pem = Pem {
            cert: cert.pem(),
            key: key.serialize_pem(),
        };
        Ok(SiteCa {
            issuer: Issuer::new(params, key),
            pem,
        })
    }

    /// The authority's own certificate and key.
    pub fn pem(&self) -> &Pem {
        &self.pem
    }

    /// A certificate for `common_name` (an agent's id), valid for the `hosts` its peers dial it
    /// by (IP addresses or DNS names), signed by this authority.
    pub fn issue(&self, common_name: &str, hosts: &[String]) -> Result<Pem, CertError> {
        let err = |source| CertError::Rcgen {
            name: common_name.to_string(),
            source,
        };
        let mut params = CertificateParams::default();
        params.distinguished_name = named(common_name);
        for h in hosts {
            if h.is_empty() {
                return Err(CertError::EmptyHost(common_name.to_string()));
            }
            params.subject_alt_names.push(match h.parse::<IpAddr>() {
                Ok(ip) => SanType::IpAddress(ip),
                Err(_) => SanType::DnsName(h.clone().try_into().map_err(err)?),
            });
        }
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
        params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        params.use_authority_key_identifier_extension = true;
        let key = KeyPair::generate().map_err(err)?;
        let cert = params.signed_by(&key, &self.issuer).map_err(err)?;
        Ok(Pem {
            cert: cert.pem(),
            key: key.serialize_pem(),
        })
    }
}

/// The hosts a certificate for processes on one machine is valid for.
pub fn loopback_hosts() -> Vec<String> {
    ["localhost", "127.0.0.1", "::1"].map(String::from).to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_site_ca_issues_pem_certificates_and_refuses_an_empty_host() {
        let ca = SiteCa::new("lab").expect("ca");
        assert!(ca.pem().cert.starts_with("-----BEGIN CERTIFICATE-----"));
        assert!(ca.pem().key.contains("PRIVATE KEY"));
        let leaf = ca.issue("1", &loopback_hosts()).expect("leaf");
        assert!(leaf.cert.starts_with("-----BEGIN CERTIFICATE-----"));
        assert_ne!(leaf.cert, ca.pem().cert);
        assert!(matches!(ca.issue("2", &[String::new()]), Err(CertError::EmptyHost(_))));
    }
}
