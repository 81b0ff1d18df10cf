//! The gRPC codec of every `bellows.v1` service: prost's, except that a
//! message is decoded from one contiguous slice.
//!
//! tonic hands a decoder the message as a `DecodeBuf` over its receive
//! buffer, and prost, decoding through the `Buf` trait, advances that buffer
//! field by field: for a run's rows (30 fields a sample, 500 samples a
//! message) the advancing cost as much as the decoding. Taking the message's
//! bytes first is O(1) (`BytesMut::split_to`), and prost's decoding from a
//! `&[u8]` is a pointer bump a field. Encoding is prost's own.

use std::marker::PhantomData;

use prost::Message;
use prost::bytes::Buf;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};

/// The codec: `T` is what this side sends, `U` what it receives.
#[derive(Debug, Clone, Copy)]
pub struct SliceCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for SliceCodec<T, U> {
    fn default() -> Self {
        SliceCodec(PhantomData)
    }
}

impl<T, U> Codec for SliceCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = tonic_prost::ProstEncoder<T>;
    type Decoder = SliceDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        tonic_prost::ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        SliceDecoder(PhantomData)
    }
}

/// Decodes a `U` from the message's bytes taken whole.
#[derive(Debug, Clone, Copy)]
pub struct SliceDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for SliceDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        decode_whole(buf).map(Some)
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

/// Takes all of `buf` (one message) and decodes it from the one slice.
fn decode_whole<U: Message + Default>(buf: &mut impl Buf) -> Result<U, Status> {
    let bytes = buf.copy_to_bytes(buf.remaining());
    // INTERNAL, as tonic's own codec and gRPC's status code table say for a message that does not parse.
    U::decode(&bytes[..]).map_err(|e| Status::internal(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::bytes::{BufMut, BytesMut};

    #[test]
    fn a_message_decodes_as_prost_decodes_it_and_garbage_is_an_internal_error() {
        let sample = crate::v1::RunSample {
            sequence: 7,
            inductance_h: vec![1.2e-5, f64::NAN, 1.3e-5, 1.1e-5],
            channel_flags: vec![String::new(), "AMPLITUDE".into(), String::new(), String::new()],
            held: Some(true),
            ..Default::default()
        };
        let msg = crate::v1::ReadRunResponse { samples: vec![sample.clone(), sample], ..Default::default() };
        let mut buf = BytesMut::new();
        msg.encode(&mut buf).expect("a BytesMut grows");
        let len = buf.len();
        buf.put_slice(b"next message");
        let mut one = buf.split_to(len);
        let got: crate::v1::ReadRunResponse = decode_whole(&mut one).expect("it parses");
        let want = crate::v1::ReadRunResponse::decode(&msg.encode_to_vec()[..]).expect("prost parses its own");
        // Debug, since NaN != NaN.
        assert_eq!(format!("{got:?}"), format!("{want:?}"));
        assert_eq!(&buf[..], b"next message", "only the message's bytes are taken");
        let mut junk = BytesMut::from(&[0xff_u8, 0xff, 0xff][..]);
        let err = decode_whole::<crate::v1::ReadRunResponse>(&mut junk).expect_err("garbage does not parse");
        assert_eq!(err.code(), tonic::Code::Internal);
    }
}
